"""Every option of every subcommand explained (issue 38, point 7) and one budget-fraction rule for
every command that takes one (point 4)."""

from __future__ import annotations

import argparse

import pytest

from plasticity_backdoor.cli import build_parser, main
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study import cases, grid

FLAGS = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse.BooleanOptionalAction)


def _options(parser: argparse.ArgumentParser, prog: str):
    """(command, action) for every option and positional of ``parser`` and its subcommands."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, f"{prog} {name}")
        elif not isinstance(action, argparse._HelpAction):
            yield prog, action


def _problem(action: argparse.Action) -> str | None:
    text = action.help
    if not text or text == argparse.SUPPRESS:
        return "no help"
    if "\n" in text:
        return "a help of more than one line"
    if action.choices is not None and not all(str(c) in text for c in action.choices):
        return f"a help that does not name its choices {list(action.choices)}"
    if not isinstance(action, FLAGS) and not action.required and "default" not in text and action.nargs != "+":
        return "a help that does not say its default"
    return None


def test_every_option_of_every_subcommand_has_a_one_line_help_with_its_default():
    bad = [f"{prog} {'/'.join(a.option_strings) or a.dest}: {why}"
           for prog, a in _options(build_parser(), "pbd") if (why := _problem(a))]
    assert not bad, "\n".join(bad)


def test_the_walk_finds_an_option_without_help():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers()
    sub.add_parser("x").add_argument("--bare", default=3)
    (_, action), = [(prog, a) for prog, a in _options(p, "p") if a.option_strings == ["--bare"]]
    assert _problem(action) == "no help"
    action.help = "a number"
    assert _problem(action) == "a help that does not say its default"


@pytest.mark.parametrize("argv", [
    ["run", "--task", "0", "--scale", "1.5"],
    ["zoo", "train", "--scale", "1.5"],
    ["study", "--grid", "rq1", "--budget-fraction", "1.5", "--list", "--no-eta"],
])
def test_a_budget_fraction_above_one_is_refused_alike_everywhere(argv, tmp_path, capsys):
    assert main([*argv, *(["--zoo", str(tmp_path / "z")] if argv[0] == "zoo" else [])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and cases.FRACTION_ALLOWED in err[0] and "got 1.5" in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_the_api_and_the_grids_share_the_rule():
    for bad in (1.5, 0, -0.1, float("nan"), True, "0.5"):
        with pytest.raises(ConfigError, match=r"\(0, 1\]"):
            cases.check_fraction(bad)
    assert cases.check_fraction(1) == 1.0
    with pytest.raises(ConfigError, match="^fraction must be a number in"):
        cases.build(cases.CaseRequest(env="CartPole-v1", task=0, fraction=2.0))
    with pytest.raises(ConfigError, match="^budget fraction must be a number in"):
        grid.expand(grid.load("rq1"), budget_fraction=1.01)


def test_a_run_too_big_for_memory_names_what_pbd_run_has(capsys):
    """`pbd run` has no --max-batch: its refusal says fewer seeds (issue 38, point 8)."""
    assert main(["run", "--task", "0", "--seeds", "1000000"]) == 2
    err = capsys.readouterr().err
    assert "use fewer seeds" in err and "--max-batch" not in err
