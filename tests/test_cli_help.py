"""Every `reach-stack` command and sub-command answers --help with its usage (exit 0)."""

from __future__ import annotations

import argparse

import pytest

from reach_stack.cli import build_parser, main


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command path below `parser` (e.g. ("bench", "train")), found from its sub-parsers."""
    found = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found += [(*prefix, name), *_commands(sub, (*prefix, name))]
    return found


COMMANDS = _commands(build_parser())


def test_the_command_list_holds_the_main_commands():
    assert {("train",), ("eval",), ("deploy",), ("average",), ("experiment",), ("bench", "train")} <= set(COMMANDS)


@pytest.mark.parametrize("command", COMMANDS, ids=" ".join)
def test_every_command_has_help(command, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    assert f"usage: reach-stack {' '.join(command)}" in capsys.readouterr().out


def _choices(parser: argparse.ArgumentParser) -> set[str]:
    return {name for action in parser._actions if isinstance(action, argparse._SubParsersAction)
            for name in action.choices}


def test_a_command_line_builds_its_own_command_and_anything_else_builds_every_command(capsys):
    every = _choices(build_parser())
    assert _choices(build_parser("mock-arm")) == {"mock-arm"}
    assert _choices(build_parser("--help")) == every and _choices(build_parser("mock_arm")) == every
    with pytest.raises(SystemExit) as exit_info:
        main(["no-such-command"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'no-such-command'" in err and "mock-arm" in err and "deploy" in err
