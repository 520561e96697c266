"""The command line's own behaviour: warnings shown as one line while a command runs."""

from __future__ import annotations

import sys
import types
import warnings

import pytest

from pursuit_replay import cli


def test_one_line_warnings_prints_prog_and_message_only(capsys: pytest.CaptureFixture[str]) -> None:
    saved = warnings.showwarning
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        with cli.one_line_warnings("pursuit-replay sweep"):
            warnings.warn("member 3 left out:\n  jump at site 2", UserWarning, stacklevel=1)
    err = capsys.readouterr().err
    assert err == "pursuit-replay sweep: warning: member 3 left out: jump at site 2\n"
    assert warnings.showwarning is saved


def test_one_line_warnings_keeps_filters(capsys: pytest.CaptureFixture[str]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with cli.one_line_warnings("p"):
            warnings.warn("hidden", UserWarning, stacklevel=1)
    assert capsys.readouterr().err == ""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with cli.one_line_warnings("p"), pytest.raises(UserWarning, match="raised"):
            warnings.warn("raised", UserWarning, stacklevel=1)


def _fake_command(monkeypatch: pytest.MonkeyPatch) -> list[object]:
    seen: list[object] = []
    mod = types.ModuleType("_fake_warning_command")
    mod.HELP = "warn once"  # type: ignore[attr-defined]
    mod.add_arguments = lambda parser: None  # type: ignore[attr-defined]

    def run(args: object) -> int:
        seen.append(warnings.showwarning)
        warnings.warn("identification fell back to order 4", RuntimeWarning, stacklevel=1)
        return 0

    mod.run = run  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "_fake_warning_command", mod)
    monkeypatch.setitem(cli.COMMANDS, "fakewarn", "_fake_warning_command")
    return seen


def test_main_shows_a_commands_warnings_as_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    _fake_command(monkeypatch)
    monkeypatch.delenv("PURSUIT_REPLAY_DEBUG", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        assert cli.main(["fakewarn"]) == 0
    err = capsys.readouterr().err
    assert err == "pursuit-replay fakewarn: warning: identification fell back to order 4\n"


def test_debug_keeps_pythons_warning_display(monkeypatch: pytest.MonkeyPatch) -> None:
    seen = _fake_command(monkeypatch)
    monkeypatch.setenv("PURSUIT_REPLAY_DEBUG", "1")
    before = warnings.showwarning
    with pytest.warns(RuntimeWarning, match="fell back"):
        assert cli.main(["fakewarn"]) == 0
    assert seen == [before]


@pytest.mark.parametrize(
    "argv",
    [
        ["record", "tradeoff-chained-mass"],
        ["sweep", "tradeoff-chained-mass"],
        ["record", "chained-mass", "--max-missions", "1"],
        ["sweep", "chained-mass", "--max-missions", "1"],
    ],
    ids=["record-study", "sweep-study", "record-too-many", "sweep-too-many"],
)
def test_refused_input_leaves_no_output_folder(
    argv: list[str], tmp_path: object, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from pathlib import Path

    monkeypatch.setattr(sys.stdin, "isatty", lambda: False)  # never ask: refuse
    out = Path(str(tmp_path)) / "nested" / "logs"
    assert cli.main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error:" in err[0], err
    assert not out.parent.exists()
