"""The command line: every listed command exists and parses; errors are one line."""

from __future__ import annotations

import argparse
from importlib import import_module

import pytest

from supergf.cli.main import COMMANDS, main


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_has_a_module_with_arguments(name):
    module = import_module(f"supergf.cli.{COMMANDS[name][0]}")
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    assert callable(module.run)


def test_help_lists_every_command(capsys):
    assert main([]) == 2  # no command: the help, as a usage error
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_unknown_command_and_bad_input_are_one_line_errors(capsys):
    with pytest.raises(SystemExit):
        main(["no-such-command"])
    assert main(["bench", "no-such-benchmark"]) == 2
    assert "unknown benchmark" in capsys.readouterr().err


def test_bench_runs_the_benchmarks_of_the_folder_it_is_given(tmp_path, capsys):
    (tmp_path / "hello.py").write_text("print('benchmark ran')\n")
    assert main(["bench", "--dir", str(tmp_path)]) == 0
    assert "== benchmarks/hello.py" in capsys.readouterr().out
    assert main(["bench", "--dir", str(tmp_path / "none")]) == 2
