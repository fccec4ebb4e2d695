"""One source of truth: the generated C header and Python module match the TOML spec."""

from __future__ import annotations

import pytest

from protocol import gen


def test_that_generated_files_are_fresh() -> None:
    spec = gen.load_spec()
    for path, text in gen.outputs(spec).items():
        assert path.read_text() == text, f"{path} is stale: run python -m protocol.gen"


def test_that_the_generator_rejects_a_range_that_does_not_fit_its_type(tmp_path) -> None:
    text = gen.SPEC_PATH.read_text().replace("min = -800, max = 800 }", "min = -800, max = 80000 }", 1)
    bad = tmp_path / "spec.toml"
    bad.write_text(text)
    with pytest.raises(gen.SpecError, match="does not fit int16"):
        gen.load_spec(bad)


def test_that_the_check_mode_reports_a_stale_header(tmp_path, monkeypatch) -> None:
    stale = tmp_path / "udssc_proto.h"
    stale.write_text("/* old */\n")
    monkeypatch.setattr(gen, "C_HEADER_PATH", stale)
    assert gen.main(["--check"]) == 1
    assert stale.read_text() == "/* old */\n"  # --check never writes
