"""Every console script's --help tells each option's real default (never "default: None")."""

from __future__ import annotations

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from run_contract.cli import DefaultsHelpFormatter

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def _help(target: str) -> str:
    module = target.split(":")[0]
    done = subprocess.run(
        [sys.executable, "-m", module, "--help"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def _options(text: str) -> list[tuple[str, str]]:
    """(option, its help text) for every option that takes a value, from argparse's layout."""
    found, current = [], None
    for line in text.splitlines():
        stripped = line.strip()
        if line.startswith("  -") and not line.startswith("  -h, --help"):
            flag, _, rest = stripped.partition("  ")
            current = [flag, rest.strip()]
            found.append(current)
        elif current is not None and line.startswith(" " * 10) and stripped:
            current[1] += " " + stripped
        elif not stripped or not line.startswith(" "):
            current = None
    return [(flag, text) for flag, text in found if " " in flag.split(",")[-1].strip()]


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_every_option_with_a_value_states_its_default(script):
    text = _help(SCRIPTS[script])
    assert "default: None" not in text
    assert _options(text), f"{script}: no option parsed from --help"
    importlib.import_module(SCRIPTS[script].split(":")[0])  # the module of the script exists
    missing = [
        flag
        for flag, help_text in _options(text)
        if "default" not in help_text and "required" not in help_text
    ]
    required = {a for a in text.split("usage:")[1].split("\n\n")[0].split() if a.startswith("--")}
    missing = [f for f in missing if f.split()[0] not in required]
    assert missing == [], f"{script}: options without a default in --help: {missing}"


def test_the_formatter_states_defaults_and_can_catch_a_silent_none():
    import argparse

    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter)
    p.add_argument("--known", type=int, default=7, help="a number")
    p.add_argument("--resolved", default=None, help="resolved later (default: the task's)")
    p.add_argument("--silent", default=None, help="no word on it")
    p.add_argument("--flag", action="store_true", help="a switch")
    options = dict(_options(p.format_help()))
    assert options["--known KNOWN"].endswith("(default: 7)")
    assert options["--resolved RESOLVED"].endswith("(default: the task's)")
    assert "default" not in options["--silent SILENT"]  # what the script test reports
    assert "--flag" not in " ".join(options)
