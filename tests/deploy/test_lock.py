"""The locks pin every package, agree with pyproject.toml's ranges, and are what is installed."""

from __future__ import annotations

import os
import re
import tomllib
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
BASE, DEV = ROOT / "requirements" / "base.lock", ROOT / "requirements" / "dev.lock"
#: the lock this environment was installed from (`make test-oldest` names requirements/oldest.txt)
INSTALLED_FROM = ROOT / os.environ.get("MATRPO_LOCK", "requirements/dev.lock")
PIN = re.compile(r"^([A-Za-z0-9_.-]+)==([^\s;#]+)")


def pins(path: Path) -> dict[str, str]:
    """{canonical name: version} of every ``name==version`` line; any other requirement line
    (a range, a URL) is an error: a lock pins exactly."""
    found = {}
    for line in path.read_text().splitlines():
        text = line.split("#")[0].strip()
        if not text or text.startswith("-"):
            continue
        match = PIN.match(text)
        assert match, f"{path.name}: not an exact pin: {line!r}"
        found[canonicalize_name(match.group(1))] = match.group(2)
    return found


def requirements(extra: str | None = None) -> list[Requirement]:
    deps = PYPROJECT["dependencies"] if extra is None else PYPROJECT["optional-dependencies"][extra]
    return [Requirement(d) for d in deps]


def test_every_range_has_a_tested_upper_bound():
    for req in requirements() + requirements("dev"):
        assert any(s.operator in ("<", "<=", "==", "~=") for s in req.specifier), req


def test_the_build_uses_the_locked_setuptools_within_a_bounded_range():
    """make and the Dockerfile build the project with the lock's setuptools (no isolated build
    environment fetching the newest release); its range, for `pip install .`, is bounded and
    holds the locked version, and so does requires-python this interpreter."""
    import sys

    from packaging.specifiers import SpecifierSet

    build = tomllib.loads((ROOT / "pyproject.toml").read_text())["build-system"]["requires"]
    locked = [  # what `make lock` pins them from
        line.strip()
        for line in (ROOT / "requirements" / "build.in").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert sorted(map(str, map(Requirement, locked))) == sorted(map(str, map(Requirement, build)))
    for req in map(Requirement, build):
        assert any(s.operator in ("<", "<=", "==", "~=") for s in req.specifier), req
        for lock in (BASE, DEV, ROOT / "requirements" / "oldest.txt"):
            assert Version(pins(lock)[canonicalize_name(req.name)]) in req.specifier, (lock, req)
    python = SpecifierSet(PYPROJECT["requires-python"])
    assert any(s.operator in ("<", "<=", "==", "~=") for s in python)
    assert Version(".".join(map(str, sys.version_info[:3]))) in python
    makefile = (ROOT / "Makefile").read_text()
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert makefile.count("--no-build-isolation --no-deps -e .") == 2  # make test, test-oldest
    assert "pip install --no-build-isolation --no-deps ." in dockerfile
    assert not re.search(r"pip install (?!--no-build-isolation)[^\n]*-e ", makefile)


@pytest.mark.parametrize(("lock", "extra"), [(BASE, None), (DEV, "dev")])
def test_the_lock_pins_every_dependency_within_its_range(lock, extra):
    pinned = pins(lock)
    wanted = requirements() + (requirements(extra) if extra else [])
    for req in wanted:
        name = canonicalize_name(req.name)
        if name == "torch":  # the user's choice of build (TORCH_SPEC), never locked
            assert name not in pinned
            continue
        assert name in pinned, f"{lock.name} does not pin {req.name}"
        assert req.specifier.contains(Version(pinned[name])), (req, pinned[name])


def test_the_dev_lock_keeps_the_base_lock_versions():
    base, dev = pins(BASE), pins(DEV)
    assert {n: dev.get(n) for n in base} == base


def test_the_installed_packages_are_the_locked_ones():
    """What `make test` / `make test-oldest` installed: every pin of the lock, at its version,
    and a torch inside pyproject.toml's range."""
    locked = pins(INSTALLED_FROM)
    installed = {}
    for name in locked:
        try:
            installed[name] = version(name)
        except PackageNotFoundError:
            installed[name] = None
    assert installed == locked
    (torch_req,) = [r for r in requirements() if r.name == "torch"]
    assert torch_req.specifier.contains(Version(version("torch")), prereleases=True)


def test_a_loose_line_in_a_lock_is_refused(tmp_path):
    bad = tmp_path / "bad.lock"
    bad.write_text("numpy==2.4.6\nmpe2>=1.0\n")
    with pytest.raises(AssertionError, match="not an exact pin"):
        pins(bad)
