"""The command line: every listed command exists and parses; errors are one line."""

from __future__ import annotations

import argparse
from importlib import import_module

import pytest

from supergf.cli.main import COMMANDS, main


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_every_command_is_wired_to_its_module_and_its_arguments(name, capsys):
    module = import_module(f"supergf.cli.{COMMANDS[name][0]}")
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    with pytest.raises(SystemExit) as exited:
        main([name, "--help"])
    assert exited.value.code == 0
    shown = capsys.readouterr().out
    for action in parser._actions:
        assert all(option in shown for option in action.option_strings), (name, action.option_strings)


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


def registry_options() -> dict[tuple[str, str], list]:
    """(command, option) -> the option's choices, for every option named after a registry."""
    found = {}
    for name, (module, _) in COMMANDS.items():
        parser = argparse.ArgumentParser()
        import_module(f"supergf.cli.{module}").add_arguments(parser)
        for action in parser._actions:
            dest = {"extract.frontend": "frontend", "match.matcher": "matcher", "retrieval.index": "index"}.get(
                action.dest, action.dest)
            if dest in ("frontend", "matcher", "index"):
                found[name, dest] = action.choices
    return found


def test_cli_choices_are_the_registry_keys():
    from supergf.features import FRONTENDS
    from supergf.matching import MATCHERS
    from supergf.retrieval import INDEX_KINDS

    registries = {"frontend": FRONTENDS, "matcher": MATCHERS, "index": INDEX_KINDS}
    options = registry_options()
    assert {("extract", "frontend"), ("pipeline", "frontend"), ("match", "matcher"), ("pipeline", "matcher"),
            ("eval-vpr", "matcher"), ("retrieve", "index"), ("pairs", "index"), ("eval-vpr", "index")} <= set(options)
    for (command, dest), choices in options.items():
        assert set(choices) == set(registries[dest]), f"supergf {command} --{dest}"


def test_the_demo_refuses_a_frontend_it_has_no_rows_for(tmp_path, capsys):
    """The demo's rows are XFeat's (LighterGlue) or SIFT's (nn-ratio); another frontend is one line."""
    assert main(["demo", "--out", str(tmp_path / "demo"), "--town", "town-tiny", "--frontend", "aliked"]) == 2
    assert "the demo runs xfeat or sift features, not aliked" in capsys.readouterr().err


def test_every_registered_matcher_builds():
    from supergf.matching import MATCHERS
    from supergf.matching.match import MatchError, PairMatcher, glue_matcher, make_matcher, nn_matcher
    from supergf.plugins import load_entry

    factories = {name: load_entry(entry) for name, entry in MATCHERS.items()}
    assert factories == {"nn-mutual": nn_matcher, "nn-ratio": nn_matcher, "lightglue": glue_matcher,
                         "lighterglue": glue_matcher}
    assert isinstance(make_matcher("nn-ratio"), PairMatcher)
    with pytest.raises(MatchError, match="choose one of"):
        make_matcher("superglue")


@pytest.mark.parametrize(("given", "expected"), [([], 10.0), (["--denoise-above", "0"], 0.0)])
def test_pipeline_passes_denoise_above_to_extract(tmp_path, monkeypatch, given, expected):
    import numpy as np

    from supergf.features import extract
    from supergf.io.images import write_jpeg

    for folder in ("db", "queries"):
        (tmp_path / folder).mkdir()
        write_jpeg(tmp_path / folder / "a.jpg", np.zeros((64, 64, 3), np.uint8))
    (tmp_path / "poses.txt").write_text("a.jpg 1 0 0 0 0 0 0\n")
    (tmp_path / "cameras.txt").write_text("a.jpg PINHOLE 64 64 50 50 32 32\n")
    seen = []

    class Stop(Exception):
        pass

    def extract_features(*args, **kwargs):
        seen.append(args[2].denoise_above)
        raise Stop

    monkeypatch.setattr(extract, "extract_features", extract_features)
    with pytest.raises(Stop):
        main(["pipeline", "--db", str(tmp_path / "db"), "--db-poses", str(tmp_path / "poses.txt"),
              "--cameras", str(tmp_path / "cameras.txt"), "--queries", str(tmp_path / "queries"),
              "--out", str(tmp_path / "out"), *given])
    assert seen == [expected]
