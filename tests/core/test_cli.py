"""The headless command line: --help lists every command; a command that is not built
yet says so and exits non-zero; a built one answers --help; so do the experiments."""
from __future__ import annotations

import importlib.util
import subprocess
import sys

import pytest

from bpy_helpers import REPO

SPEC_COMMANDS = ["demo", "analyze", "estimate", "bench", "experiment"]


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "cloud_inverse", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_spec_commands():
    p = _cli("--help")
    assert p.returncode == 0, p.stderr
    for cmd in SPEC_COMMANDS:
        assert cmd in p.stdout, f"'{cmd}' missing from --help"


def test_no_command_prints_help_and_fails():
    p = _cli()
    assert p.returncode != 0
    assert "COMMAND" in p.stdout + p.stderr


@pytest.mark.parametrize("cmd", SPEC_COMMANDS)
def test_each_command_is_built_or_says_it_is_not(cmd):
    built = importlib.util.find_spec(f"cloud_inverse.commands.{cmd}") is not None
    if built:
        p = _cli(cmd, "--help")
        assert p.returncode == 0, p.stderr[-2000:]
        assert "usage" in p.stdout.lower()
    else:
        p = _cli(cmd)
        assert p.returncode != 0
        assert "not built yet" in p.stderr and len(p.stderr.strip().splitlines()) == 1


def test_unknown_command_fails():
    p = _cli("frobnicate")
    assert p.returncode != 0 and "invalid choice" in p.stderr


def test_unbuilt_command_message(monkeypatch, capsys):
    """The dispatcher's answer for a listed command whose module does not exist yet."""
    from cloud_inverse import cli
    monkeypatch.setitem(cli.COMMANDS, "not_a_real_command", "placeholder")
    assert cli.main(["not_a_real_command"]) != 0
    err = capsys.readouterr().err.strip()
    assert err == "error: 'not_a_real_command' is not built yet"


def test_each_experiment_is_built_or_says_it_is_not():
    """Every listed experiment answers --help, or (its module missing) one line."""
    from cloud_inverse.commands.experiment import EXPERIMENTS
    for name in EXPERIMENTS:
        if importlib.util.find_spec(f"cloud_inverse.commands.experiment.{name}") is not None:
            p = _cli("experiment", name, "--help")
            assert p.returncode == 0 and "usage" in p.stdout.lower(), (name, p.stderr[-2000:])
        else:
            p = _cli("experiment", name)
            assert p.returncode == 2 and p.stderr.strip() == f"error: 'experiment {name}' is not built yet", name


def test_experiment_without_a_name_fails_in_one_line():
    p = _cli("experiment")
    assert p.returncode == 2 and p.stderr.strip().startswith("error: name an experiment")


def test_demo_and_estimate_take_the_same_light_rules():
    """`demo --light` (so scripts/shared_photos.py can compare rules) offers what
    `estimate --light` offers, with the same default."""
    import argparse
    from cloud_inverse.commands import demo, estimate
    rules = []
    for mod in (demo, estimate):
        p = argparse.ArgumentParser()
        mod.add_arguments(p)
        act = next(a for a in p._actions if a.dest == "light")
        rules.append((tuple(act.choices), act.default))
    assert rules[0] == rules[1] and rules[0][1] == "best", rules
