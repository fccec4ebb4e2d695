"""`udssc mainframe` refuses nonsense at once: one clear line naming the problem, non-zero exit, no traceback."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest

from mainframe.cli import main


@pytest.fixture
def busy_port() -> Iterator[int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    yield s.getsockname()[1]
    s.close()


def _bad_args(tmp_path: Path, busy: int) -> dict[str, tuple[list[str], str]]:
    (tmp_path / "bad.json").write_text('{"schema": "udssc.map/1", "name": ')  # cut JSON
    (tmp_path / "not.mcap").write_text("hello")
    return {
        "unknown map": (["--map", "nosuch"], "map 'nosuch': no such bundled map"),
        "broken map": (["--map", str(tmp_path / "bad.json")], "map '"),
        "invalid port": (["--listen", "tcp/127.0.0.1:99999"], "invalid port"),
        "port in use": (["--listen", f"tcp/127.0.0.1:{busy}"], "Address already in use"),
        "missing replay": (["--pose-source", "replay"], "no such recording 'run.mcap'"),
        "no endpoint form": (["--listen", "bogus"], "router.listen"),
        "page on the LAN without a token": (["--listen", f"tcp/127.0.0.1:{_free()}", "--web", "0.0.0.0:0"], "token"),
        "bad web address": (["--web", "localhost:http"], "[HOST:]PORT"),
    }


def _free() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("case", ["unknown map", "broken map", "invalid port", "port in use", "missing replay",
                                  "no endpoint form", "page on the LAN without a token", "bad web address"])
def test_that_the_mainframe_refuses_bad_startup_input_with_one_clear_line(
        case: str, tmp_path: Path, busy_port: int, capsys: pytest.CaptureFixture[str],
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the default replay path, run.mcap, does not exist here
    args, expected = _bad_args(tmp_path, busy_port)[case]
    rc = main(args)
    err = capsys.readouterr().err
    assert rc != 0
    assert err.startswith("udssc mainframe: ") and expected in err, err
    assert "Traceback" not in err and " at /root/" not in err


@pytest.mark.timeout(60)
def test_that_a_replay_file_that_is_not_a_recording_is_refused(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "not.mcap"
    bad.write_text("hello")
    cfg = tmp_path / "mf.toml"
    cfg.write_text(f'[poses]\nsource = "replay"\n[poses.replay]\npath = "{bad}"\n')
    assert main(["--config", str(cfg)]) == 2
    assert "not an MCAP recording" in capsys.readouterr().err
