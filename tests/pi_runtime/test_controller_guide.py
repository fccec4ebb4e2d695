"""The plugin author's guide (docs/controllers.md) is true: its code runs, its tables are the code's
fields, its signatures are the code's; and the fake context it teaches (pi_runtime.controllers.testing)
is the context a car gives.

How the guide's code is run: every ```python block, in the order of the page, in one module namespace
(a block may use what an earlier one defined). A block preceded by a line ``<!-- not run -->`` is a
fragment: it is only parsed (it must still be Python), and there are at most MAX_NOT_RUN of them.
"""

from __future__ import annotations

import ast
import dataclasses
import importlib
import inspect
import logging
import math
import re
import sys
import time
import types
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest

import pi_runtime.merging as merging
from pi_runtime.config import CarConfig
from pi_runtime.controllers import testing
from pi_runtime.controllers.api import Decision, NoMemo, Share, ZoneContext, ZoneController
from pi_runtime.controllers.testing import NotAsked, default_params, fake_context, other_car, tick, tick_s
from protocol.citymap import load_map
from protocol.zenoh_v1 import InfoSet, QueueEntry, QueueSnapshot

GUIDE = Path(__file__).resolve().parents[2] / "docs" / "controllers.md"
NOT_RUN = "<!-- not run -->"
MAX_NOT_RUN = 2  # fragments are the exception: a block that does not run can be wrong unnoticed
MERGE = load_map("merge")


@dataclass(frozen=True)
class Block:
    line: int  # where its code starts in the guide (1-based)
    code: str
    run: bool


def guide_text() -> str:
    return GUIDE.read_text()


def python_blocks(text: str) -> list[Block]:
    """Every ```python block of the guide, with whether it is run (no ``<!-- not run -->`` before it)."""
    lines = text.splitlines()
    out, k = [], 0
    while k < len(lines):
        if lines[k].strip() == "```python":
            before = next((ln.strip() for ln in reversed(lines[:k]) if ln.strip()), "")
            end = next(m for m in range(k + 1, len(lines)) if lines[m].strip() == "```")
            out.append(Block(k + 2, "\n".join(lines[k + 1:end]) + "\n", before != NOT_RUN))
            k = end
        k += 1
    return out


def section(text: str, heading: str) -> str:
    """The text under the heading that starts with ``heading``, up to the next heading."""
    lines = text.splitlines()
    start = next(k for k, ln in enumerate(lines) if ln.startswith("#") and ln.lstrip("#").strip().startswith(heading))
    end = next((k for k in range(start + 1, len(lines)) if lines[k].startswith("#")), len(lines))
    return "\n".join(lines[start + 1:end])


def table_rows(text: str) -> list[list[str]]:
    """The body rows of every Markdown table in ``text``, as cells."""
    rows = []
    for ln in text.splitlines():
        if not ln.startswith("|"):
            continue
        cells = [c.strip() for c in ln.strip().strip("|").split("|")]
        if all(set(c) <= set("-: ") for c in cells):
            continue  # the separator
        rows.append(cells)
    # drop each table's header: the row just before a separator line
    headers = set()
    body_lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    for k, ln in enumerate(body_lines[1:], 1):
        if set(ln.replace("|", "").strip()) <= set("-: "):
            headers.add(tuple(c.strip() for c in body_lines[k - 1].strip().strip("|").split("|")))
    return [r for r in rows if tuple(r) not in headers]


def names_in(cell: str) -> list[str]:
    """The backticked names of a table cell, without a call's parentheses: ``relation(road_id)`` -> relation."""
    return [re.sub(r"\(.*\)$", "", n) for n in re.findall(r"`([^`]+)`", cell)]


def field_names(cls: type) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)}


# ------------------------------------------------------------------ the guide's code runs


@pytest.fixture(scope="module")
def guide_namespace() -> dict[str, Any]:
    """The guide's blocks run in order in one module (registered while they run: dataclasses look
    their module up); what they defined."""
    module = types.ModuleType("controller_guide")
    sys.modules[module.__name__] = module
    try:
        for block in python_blocks(guide_text()):
            if block.run:
                # (the file name a traceback shows: the guide and the line the block starts at)
                exec(compile(block.code, f"{GUIDE.name}:{block.line}", "exec"), module.__dict__)
    finally:
        del sys.modules[module.__name__]
    return module.__dict__


def test_that_every_python_block_of_the_guide_runs(guide_namespace: dict[str, Any]) -> None:
    blocks = python_blocks(guide_text())
    assert sum(b.run for b in blocks) >= 4  # the plugins, their tests, a fault: the guide teaches by code
    for name in ("Steady", "Broken", "Turns"):
        assert issubclass(guide_namespace[name], ZoneController), name


def test_that_the_blocks_not_run_are_few_and_still_python() -> None:
    skipped = [b for b in python_blocks(guide_text()) if not b.run]
    assert len(skipped) <= MAX_NOT_RUN, f"fragments at lines {[b.line for b in skipped]}"
    for b in skipped:
        ast.parse(b.code, f"{GUIDE.name}:{b.line}")


@pytest.fixture(scope="module")
def situations() -> list[ZoneContext]:
    """Places through both zones, at rest to v_max, alone, behind a car of the other road in the queue
    (with and without its t_m), and on the other road behind a car inside the merging zone."""
    announced = other_car("s1", road="secondary", p_m=0.8, t_m_s=11.5)
    silent = other_car("s1", road="secondary", p_m=0.8)
    out = [fake_context(road="main", p_m=p_m, v_mps=v, others=others)
           for p_m in (0.0, 0.5, 0.99, 1.0, 1.39) for v in (0.0, 0.2, 0.4) for others in ((), (announced,))]
    out += [fake_context(road="main", p_m=0.5, others=[silent])]
    in_zone = other_car("m2", road="main", p_m=1.2, v_mps=0.15)
    out += [fake_context(road="secondary", p_m=p_m, others=[in_zone]) for p_m in (0.0, 0.35)]
    return out


@pytest.mark.parametrize("plugin", ["Steady", "Turns"])
def test_that_a_guide_plugin_decides_a_finite_acceleration_within_the_bounds_wherever_it_is_asked(
        plugin: str, guide_namespace: dict[str, Any], situations: list[ZoneContext]) -> None:
    cls = guide_namespace[plugin]
    for ctx in situations:
        d = cls().decide(ctx, cls.Memo())
        b = ctx.params.bounds
        assert math.isfinite(d.u_mps2) and b.u_min_mps2 <= d.u_mps2 <= b.u_max_mps2, (ctx.pos, ctx.v_mps)


@pytest.mark.parametrize("plugin", ["Steady", "Turns"])
def test_that_a_guide_plugin_passes_the_cars_sandbox_without_a_fault(plugin: str,
                                                                      guide_namespace: dict[str, Any]) -> None:
    cls = guide_namespace[plugin]
    s1 = other_car("s1", road="secondary", p_m=0.7, t_m_s=12.0)
    for ctx in (fake_context(p_m=0.3), fake_context(p_m=0.3, others=[s1]), fake_context(p_m=1.1)):
        t = tick(cls(), ctx, name=plugin.lower())
        assert not t.fell_back and t.mode not in ("fallback", "rejected")
        assert all(t.counters.get(k, 0) == 0 for k in ("plugin_errors", "plugin_overruns", "fallbacks"))


def test_that_the_turns_example_announces_a_time_its_car_can_keep(guide_namespace: dict[str, Any]) -> None:
    turns = guide_namespace["Turns"]
    s1 = other_car("s1", road="secondary", p_m=0.7, t_m_s=12.0)
    ctx = fake_context(road="main", p_m=0.3, others=[s1])
    t = tick(turns(), ctx, name="turns")
    reachable = ctx.now_s + ctx.dist_to_zone_m / ctx.params.bounds.v_max_mps
    assert t.share.t_m_s >= max(reachable, s1.t_f_s)  # after the other road's car has left the zone
    assert t.counters.get("share_corrected", 0) == 0


# ------------------------------------------------------------------ the guide's tables are the code's


def test_that_the_context_table_names_every_attribute_of_zone_context() -> None:
    text = section(guide_text(), "What you are given: `ctx`")
    documented = {n for row in table_rows(text) for n in names_in(row[0])}
    public = field_names(ZoneContext) | {n for n, v in vars(ZoneContext).items()
                                         if not n.startswith("_") and (callable(v) or isinstance(v, property))}
    assert documented == public


@pytest.mark.parametrize(("heading", "classes"), [
    ("The other cars: `InfoSet`", (InfoSet,)),
    ("The queue: `QueueSnapshot` and `QueueEntry`", (QueueSnapshot, QueueEntry)),
])
def test_that_a_message_table_names_exactly_the_fields_of_its_messages(heading: str, classes: tuple[type, ...]) -> None:
    documented = {n for row in table_rows(section(guide_text(), heading)) for n in names_in(row[0])}
    if len(classes) == 1:
        assert documented == field_names(classes[0])
    else:
        assert documented == {f"{c.__name__}.{f}" for c in classes for f in field_names(c)}


def _default_of(params: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        params = getattr(params, part)
    return params


def test_that_the_params_table_is_the_cars_parameters_with_their_defaults_and_keys() -> None:
    rows = table_rows(section(guide_text(), "`ctx.params`"))
    prm, cfg = default_params(), CarConfig(id="guide")
    leaves = set()  # the fields, and those of the nested bounds and IDM parameters as bounds.u_min_mps2, ...
    for f in dataclasses.fields(prm):
        inner = getattr(prm, f.name)
        if dataclasses.is_dataclass(inner):
            leaves |= {f"{f.name}.{g.name}" for g in dataclasses.fields(inner)}
        else:
            leaves.add(f.name)
    assert {names_in(r[0])[0] for r in rows} == leaves
    for name_cell, _type, key_cell, default_cell, _meaning in rows:
        name = names_in(name_cell)[0]
        value = _default_of(prm, name)
        try:
            documented = ast.literal_eval(default_cell)
        except (ValueError, SyntaxError):
            documented = default_cell  # a bare word: a string default
        assert documented == value, f"{name}: the guide says {default_cell}, a car has {value!r}"
        key = re.fullmatch(r"`\[(\w+)\] (\w+)`", key_cell)
        if key is not None:  # a config key: it exists, and is where the value comes from
            assert _default_of(getattr(cfg, key[1]), key[2]) == value, f"{name}: [{key[1]}] {key[2]}"
        else:
            assert key_cell in ("(none)", "`[controllers.<name>]`"), key_cell


def test_that_the_share_table_and_the_constructors_shown_are_the_codes() -> None:
    text = section(guide_text(), "What you return: `Decision`")
    assert {names_in(r[0])[0] for r in table_rows(text)} == field_names(Share)
    for cls in (Decision, Share):
        shown = re.search(rf"`({cls.__name__}\([^`]*\))`:", text)
        assert shown is not None, cls.__name__
        call = ast.parse(shown[1], mode="eval").body
        assert isinstance(call, ast.Call)
        fields = dataclasses.fields(cls)
        required = [f.name for f in fields if f.default is dataclasses.MISSING]
        assert [a.id for a in call.args if isinstance(a, ast.Name)] == required
        assert {k.arg: ast.literal_eval(k.value) for k in call.keywords} == {
            f.name: f.default for f in fields if f.default is not dataclasses.MISSING}


def test_that_every_name_of_the_import_table_imports_from_where_it_says() -> None:

    rows = table_rows(section(guide_text(), "Where things come from"))
    assert rows
    for names_cell, module_cell, _what in rows:
        module = importlib.import_module(names_in(module_cell)[0])
        for name in names_in(names_cell):
            assert hasattr(module, name), f"{module.__name__}.{name}"


def _params_of(sig_text: str, namespace: dict[str, Any] | None = None) -> list[tuple[str, str, Any]]:
    """(name, kind, default) of each parameter of a signature written as ``name(...)``; defaults are
    literals, or with ``namespace`` (a module's) its names too."""
    fn = ast.parse(f"def {sig_text}: pass").body[0]
    assert isinstance(fn, ast.FunctionDef)

    def value(node: ast.expr) -> Any:
        return ast.literal_eval(node) if namespace is None else eval(ast.unparse(node), dict(namespace))

    a = fn.args
    pos = [*a.posonlyargs, *a.args]
    pos_defaults = [inspect.Parameter.empty] * (len(pos) - len(a.defaults)) + [value(d) for d in a.defaults]
    out = [(p.arg, "positional", d) for p, d in zip(pos, pos_defaults, strict=True)]
    out += [(p.arg, "keyword", inspect.Parameter.empty if d is None else value(d))
            for p, d in zip(a.kwonlyargs, a.kw_defaults, strict=True)]
    return out


def _real_params(fn: Callable[..., Any]) -> list[tuple[str, str, Any]]:
    """(name, kind, default) of each parameter of ``fn`` as its source declares it (read from the
    module's ``.py`` file: a compiled build's functions report every parameter as positional)."""
    source = GUIDE.parents[1] / Path(*fn.__module__.split(".")).with_suffix(".py")
    tree = ast.parse(source.read_text())
    node = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == fn.__name__)
    return _params_of(ast.unparse(node).split("def ", 1)[1].split(") ->")[0] + ")",
                      vars(importlib.import_module(fn.__module__)))


def test_that_the_helper_signatures_of_the_guide_are_the_codes() -> None:
    block = next(b for b in python_blocks(guide_text()) if not b.run and "def follow_accel(" in b.code)
    defs = [n for n in ast.parse(block.code).body if isinstance(n, ast.FunctionDef)]
    assert {d.name for d in defs} >= {"follow_accel", "stop_accel", "merge_time", "plan_profile"}
    for d in defs:
        real = getattr(merging, d.name)
        shown = _params_of(ast.unparse(d).split("def ", 1)[1].split(") ->")[0] + ")")
        assert shown == _real_params(real), d.name


def test_that_the_testing_helpers_are_shown_with_their_real_signatures() -> None:
    text = section(guide_text(), "Test it without an engine")
    shown = {m[2]: " ".join(m[1].split()) for m in re.finditer(r"`((\w+)\([^`]*\)) -> [^`]+`", text)}
    public = {n for n, v in vars(testing).items() if inspect.isfunction(v) and v.__module__ == testing.__name__
              and not n.startswith("_")}
    assert set(shown) == public
    for name, sig in shown.items():
        assert _params_of(sig) == _real_params(getattr(testing, name)), name


# ------------------------------------------------------------------ the fake context is the car's


def test_that_the_fake_context_is_placed_in_the_real_maps_zone() -> None:
    zone = MERGE.zone("merge1")
    L, S = zone.control_length_m, zone.length_m
    for road in ("main", "secondary"):
        for p_m, region in ((0.0, "control"), (0.5, "control"), (L - 1e-6, "control"), (L, "merge"),
                            (L + S - 1e-6, "merge")):
            ctx = fake_context(road=road, p_m=p_m)
            assert ctx.zone == zone and ctx.pos.zone_pass.length_m == pytest.approx(S)
            assert ctx.road_id == road and ctx.pos.region == region and ctx.pos.p_m == p_m
            assert ctx.dist_to_zone_m == pytest.approx(L - p_m)
            assert ctx.road_length_m == pytest.approx(MERGE.road(road).length_m)
        for outside in (-0.01, L + S, L + S + 0.5):
            with pytest.raises(NotAsked):
                fake_context(road=road, p_m=outside)
    with pytest.raises(ValueError, match="passes no zone"):
        fake_context(zone_id="nowhere")


def test_that_the_fake_context_takes_the_cars_defaults_and_tick() -> None:
    cfg = CarConfig(id="guide")
    assert tick_s() == pytest.approx(1.0 / cfg.service.rate_hz) and tick_s() == pytest.approx(0.02)
    ctx = fake_context(now_s=12.0, p_m=0.3)
    assert ctx.params == default_params() == merging.merge_params(cfg)
    assert ctx.v_mps == ctx.params.v_cruise_mps and ctx.ref_t_s == pytest.approx(12.0 - tick_s())
    # entered at p = 0 at its speed: t0 + p / v = the time p holds
    assert ctx.entry.p0_m == 0.0 and ctx.entry.t0_s + 0.3 / ctx.v_mps == pytest.approx(ctx.ref_t_s)
    assert ctx.share == Share() and ctx.infos == {} and ctx.lead is None
    slow = replace(default_params(), v_cruise_mps=0.1)
    assert fake_context(params=slow).v_mps == 0.1


def test_that_the_fake_context_finds_the_car_ahead_and_the_queue_as_the_car_does() -> None:
    ahead = other_car("m2", road="main", p_m=0.8, v_mps=0.2)
    behind = other_car("m0", road="main", p_m=0.1)
    s1 = other_car("s1", road="secondary", p_m=0.6, t_m_s=12.5)
    ctx = fake_context(road="main", p_m=0.3, others=[behind, ahead, s1])
    assert ctx.lead is not None and ctx.lead[0].car_id == "m2" and ctx.lead[1] == pytest.approx(0.5)
    assert ctx.queue is not None
    assert [(e.car_id, e.i, e.j) for e in ctx.queue.entries] == [("m2", 1, 1), ("s1", 2, 2), ("me", 3, 2),
                                                                ("m0", 4, 1)]
    pred = ctx.predecessor()
    assert pred is not None and pred.car_id == "s1" and ctx.zone_info("s1") is s1
    assert ctx.relation("secondary") == "merging" and ctx.relation("main") == "same_road"
    assert fake_context(others=[s1], queue=None).queue is None
    given = fake_context(others=[s1], queue=["me", "s1"])
    assert given.queue is not None
    assert [e.car_id for e in given.queue.entries] == ["me", "s1"] and given.predecessor() is None
    with pytest.raises(ValueError, match="not in the situation"):
        fake_context(queue=["me", "ghost"])
    with pytest.raises(ValueError, match="ids of their own"):
        fake_context(others=[other_car("me")])


def test_that_a_situation_in_which_the_car_asks_no_plugin_is_refused() -> None:
    stopped_ahead = other_car("m2", road="main", p_m=0.55, v_mps=0.0)
    with pytest.raises(NotAsked, match="rear-end gap"):
        fake_context(road="main", p_m=0.4, others=[stopped_ahead])
    in_zone = other_car("s1", road="secondary", p_m=1.2, v_mps=0.0)  # stalled in the merging zone
    with pytest.raises(NotAsked, match="s1 of secondary is in the merging zone"):
        fake_context(road="main", p_m=0.95, others=[in_zone])


def test_that_another_car_says_what_a_car_publishes() -> None:
    prm = default_params()
    for p_m, region in ((-0.3, "approach"), (0.2, "control"), (1.1, "merge"), (1.6, "exit")):
        y = other_car("s1", road="secondary", p_m=p_m, now_s=20.0)
        assert (y.region, y.zone_id, y.road, y.p_m) == (region, "merge1", "secondary", p_m)
        assert y.t_s == pytest.approx(20.0 - tick_s()) and y.v_mps == prm.v_cruise_mps
    y = other_car("s1", p_m=0.5, t_m_s=13.0)
    assert y.t_f_s == pytest.approx(13.0 + MERGE.zone("merge1").length_m / prm.v_srz_mps)
    assert other_car("s1", p_m=0.5, t_m_s=13.0, t_f_s=16.0).t_f_s == 16.0  # crossing slower: its own
    assert other_car("s1", p_m=0.5).t_f_s == 0.0
    # a t_m the car cannot reach is published as the earliest it can
    early = other_car("s1", p_m=0.2, now_s=10.0, t_m_s=10.1)
    assert early.t_m_s == pytest.approx(early.t_s + 0.8 / prm.bounds.v_max_mps)


# ------------------------------------------------------------------ one tick through the car's sandbox


class Scripted(ZoneController):
    """A plugin whose decision is the function it is given."""

    def __init__(self, decide: Callable[[ZoneContext], Decision]) -> None:
        super().__init__()
        self._decide = decide

    def decide(self, ctx: ZoneContext, memo: NoMemo) -> Decision:
        return self._decide(ctx)


def _raise(ctx: ZoneContext) -> Decision:
    raise ZeroDivisionError("division by zero")


def test_that_a_raising_plugin_falls_back_is_counted_and_logged_once_by_name(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="udssc.plugin"):
        t = tick(Scripted(_raise), fake_context(p_m=0.4), name="mine")
    assert t.fell_back and t.mode == "fallback" and t.reason.startswith("mine: decide raised ZeroDivisionError")
    assert t.counters["plugin_errors"] == 1 and t.counters["fallbacks"] == 1 and math.isfinite(t.u_mps2)
    logged = [r.getMessage() for r in caplog.records if r.name == "udssc.plugin"]
    assert len(logged) == 1 and logged[0].startswith("controller 'mine': decide raised ZeroDivisionError")


def test_that_a_plugin_over_its_cpu_budget_is_an_overrun() -> None:
    budget_s = 0.002

    def burn(ctx: ZoneContext) -> Decision:
        start = time.thread_time()
        while time.thread_time() - start <= 2 * budget_s:  # spend CPU time until past the budget
            pass
        return Decision(0.0)

    ctx = fake_context(params=replace(default_params(), decide_budget_s=budget_s))
    t = tick(Scripted(burn), ctx)
    assert t.fell_back and t.counters["plugin_overruns"] == 1 and t.counters.get("plugin_errors", 0) == 0


def test_that_a_reference_jumping_ahead_is_refused_but_keeps_the_pass() -> None:
    t = tick(Scripted(lambda ctx: Decision(0.0, p_m=ctx.pos.p_m + 0.3, v_mps=0.2)), fake_context(p_m=0.2))
    assert t.mode == "rejected" and not t.fell_back and t.counters["controller_rejected"] == 1
    assert t.u_mps2 == default_params().bounds.u_min_mps2
    ok = tick(Scripted(lambda ctx: Decision(0.0, p_m=ctx.pos.p_m + 0.004, v_mps=0.2)), fake_context(p_m=0.2))
    assert ok.p_m == pytest.approx(0.204) and ok.v_mps == 0.2 and ok.mode != "rejected"


def test_that_tick_hands_the_plugin_its_memo_and_its_parameters() -> None:
    @dataclass
    class Calls:
        n: int = 0

    @dataclass(frozen=True)
    class Speed:
        speed_mps: float = 0.3

    class Counting(ZoneController):
        Memo = Calls
        Params = Speed

        def decide(self, ctx: ZoneContext, memo: Calls) -> Decision:
            memo.n += 1
            assert ctx.params.controller_params is self.params
            ctx.counters["counted"] = ctx.counters.get("counted", 0) + 1
            return Decision(0.0, share=Share(1, 1, ctx.now_s + 5.0), mode=f"call {memo.n}")

    memo = Calls()
    t1 = tick(Counting(), fake_context(), memo)
    t2 = tick(Counting(), fake_context(), memo)
    assert memo.n == 2 and (t1.mode, t2.mode) == ("call 1", "call 2")
    assert t2.counters["counted"] == 1 and t2.share.t_m_s == pytest.approx(15.0)
    assert tick(Counting(), fake_context()).mode == "call 1"  # a fresh memo by default, as at a zone entry
