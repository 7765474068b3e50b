"""The console entry points and the packaging metadata a new user meets first."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
import types
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

import mope
from mope.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT / "src") + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_python_dash_m_mope_version():
    r = subprocess.run([sys.executable, "-m", "mope", "--version"], capture_output=True,
                       text=True, env=_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"mope {mope.__version__}"


def test_version_matches_pyproject(capsys):
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mope {meta['version']}"


def test_python_dash_m_mope_lists_commands():
    r = subprocess.run([sys.executable, "-m", "mope"], capture_output=True, text=True,
                       env=_env(), timeout=120)
    assert r.returncode == 0
    for name in ("synth", "run", "eval", "bench", "report", "demo"):
        assert f"  {name} " in r.stdout


def test_unknown_command_exits_2(capsys):
    assert main(["nosuch"]) == 2
    assert "unknown command 'nosuch'" in capsys.readouterr().err


def test_licence_and_citation_files():
    lic = (ROOT / "LICENSE").read_text()
    assert lic.startswith("MIT License") and "the mope authors" in lic
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["license"]["text"] == "MIT"
    import yaml

    cff = yaml.safe_load((ROOT / "CITATION.cff").read_text())
    pref = cff["preferred-citation"]
    assert pref["title"].startswith("MoPe: Motion Permanence for Robust Monocular Gaussian")
    assert pref["authors"][0] == {"family-names": "Xiao", "given-names": "Qixin",
                                  "affiliation": "University of Michigan"}
    assert cff["version"] == mope.__version__


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / "lock-cpu.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, version = line.split("==")
            pins[canonicalize_name(name)] = version.strip()
    return pins


def _reqs(path: Path) -> list[Requirement]:
    lines = [ln.split("#", 1)[0].strip() for ln in path.read_text().splitlines()]
    return [Requirement(ln) for ln in lines if ln]


@pytest.mark.parametrize("spec", ["setup-cpu.txt", "setup-rest.txt", "setup-nodeps.txt",
                                  "pyproject"])
def test_lock_pins_every_requirement_within_its_range(spec):
    """The lock must be regenerated when a requirement changes: every requirement of the CPU
    setup and every dependency of the package has a pin, inside the declared range."""
    if spec == "pyproject":
        reqs = [Requirement(r) for r in
                tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]]
    else:
        reqs = _reqs(ROOT / "requirements" / spec)
    pins = _lock()
    for r in reqs:
        name = canonicalize_name(r.name)
        assert name in pins, f"{r.name} is not pinned in requirements/lock-cpu.txt"
        assert r.specifier.contains(pins[name], prereleases=True), \
            f"{r.name}=={pins[name]} in the lock is outside {r}"


def test_declared_yaml_and_opencv_5():
    deps = {canonicalize_name(Requirement(r).name): Requirement(r) for r in
            tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]}
    assert "pyyaml" in deps
    ocv = deps["opencv-contrib-python-headless"]
    assert not ocv.specifier.contains("4.10.0") and ocv.specifier.contains("5.1.0.95")


def test_bootstrap_installs_with_the_lock_as_constraints():
    text = (ROOT / "scripts" / "bootstrap.sh").read_text()
    installs = [ln for ln in text.splitlines() if ln.strip().startswith("pip_install ")]
    assert len(installs) == 3
    assert all('-c "$lock"' in ln for ln in installs)
    assert "setup-cpu.txt" in installs[0]  # torch, pinned, before anything else


def test_opencv_4_gets_a_one_line_error():
    from mope.bench.odometry_cv import check_opencv_odometry

    fake = types.SimpleNamespace(__version__="4.10.0", rgbd=object())
    with pytest.raises(RuntimeError, match=r"needs OpenCV >= 5 .*this is OpenCV 4\.10\.0"):
        check_opencv_odometry(fake)
    import cv2

    check_opencv_odometry(cv2)  # the installed OpenCV 5 passes


FORBIDDEN = ("../shared", "DESIGN", "shared/")


def _no_outside_references(text: str, where: str) -> None:
    import re

    for word in FORBIDDEN:
        assert word not in text, f"{where} mentions {word!r}"
    assert not re.search(r"\bissues? #?\d+", text), f"{where} mentions an issue number"


@pytest.mark.parametrize("doc", ["README.md", "docs/ARCHITECTURE.md", "docs/benchmarks.md"])
def test_docs_name_nothing_outside_the_repository(doc):
    _no_outside_references((ROOT / doc).read_text(), doc)


@pytest.mark.parametrize("argv", [["run"], ["demo"], ["synth"], ["bench"], ["report"],
                                  ["eval", "traj"], ["eval", "images"]])
def test_help_texts_name_nothing_outside_the_repository(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main([*argv, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "usage" in out.lower()
    _no_outside_references(out, "mope " + " ".join(argv) + " --help")


def _help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    return capsys.readouterr().out


def test_run_help_is_short_and_help_all_is_complete(capsys):
    short = _help(["run", "--help"], capsys)
    full = _help(["run", "--help-all"], capsys)
    for flag in ("--data", "--out", "--intrinsics", "--fps", "--depth-prior", "--max-frames",
                 "--no-progress", "--verbose", "--preset"):
        assert flag in short and flag in full, flag
    assert "--permanence.tau-ins" in full and "--permanence.tau-ins" not in short
    assert "--permanence.*" in short and "--help-all" in short
    assert len(short.splitlines()) < len(full.splitlines()) / 4
    assert _help(["run", "-h"], capsys) == short


@pytest.mark.parametrize("cmd", ["run", "demo", "synth", "bench"])
def test_one_boolean_style_for_the_progress_switch(cmd, capsys):
    out = _help([cmd, "--help-all" if cmd == "run" else "--help"], capsys)
    assert "--no-progress" in out, cmd


def test_run_switches_are_flags_and_settings_take_values():
    from mope.slam.cli import _parse_run

    a = _parse_run(["--data", "d", "--out", "o", "--no-progress", "--verbose",
                    "--ablation.opacity-decay", "False"])
    assert (a.progress, a.verbose, a.slam.ablation.opacity_decay) == (False, True, False)
    a = _parse_run(["--data", "d", "--out", "o"])
    assert (a.progress, a.verbose, a.slam.ablation.opacity_decay) == (True, False, True)
