"""The package as a user installs it: a wheel in a fresh virtual environment, used from an
empty folder, finds its shipped scenarios, sweeps and page files, runs a scenario and replays it."""

from __future__ import annotations

import json
import shutil
import site
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run(command, cwd, timeout=120):
    done = subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{command}: {done.stderr[-1500:]}"
    return done.stdout


def test_an_installed_wheel_runs_a_shipped_scenario_from_an_empty_folder(tmp_path):
    # Built from a copy, so that no build/ of the checkout's (stale files included) goes in.
    source = tmp_path / "source"
    shutil.copytree(ROOT, source, symlinks=True, ignore=shutil.ignore_patterns(".git", "build", "runs", "*.egg-info", "__pycache__"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(wheels), str(source)], tmp_path)
    (wheel,) = wheels.glob("gbpswarm-*.whl")
    # gbpswarm comes from the wheel; its dependencies from the running interpreter's
    # site-packages (a virtual environment's own, where the tests run in one), named in a .pth
    # file, which puts them after the new environment's own.
    venv = tmp_path / "venv"
    _run([sys.executable, "-m", "venv", str(venv)], tmp_path)
    _run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)], tmp_path)
    purelib = _run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path)
    (Path(purelib.strip()) / "dependencies.pth").write_text("".join(f"{path}\n" for path in site.getsitepackages()))
    empty = tmp_path / "empty"
    empty.mkdir()
    python, gbpswarm = str(venv / "bin" / "python"), str(venv / "bin" / "gbpswarm")
    installed = Path(_run([python, "-c", "import sim; print(sim.__file__)"], empty).strip())
    assert installed.is_relative_to(venv)

    listing = _run([gbpswarm, "scenarios"], empty)
    assert "demo " in listing and "comms-radius " in listing and str(installed.parent / "scenarios") in listing
    runs = _run([python, "-c", "from sim.studies.experiment import load_sweep; print(len(load_sweep('comms-radius').runs()))"], empty)
    assert runs.strip() == "18"

    _run([gbpswarm, "run", "demo", "--duration", "5", "--out", "out", "--quiet"], empty)
    summary = json.loads((empty / "out" / "summary.json").read_text())
    assert summary["complete"] and summary["duration_s"] == 5
    assert sorted(path.name for path in empty.iterdir()) == ["out"]
    _run([gbpswarm, "replay", "out"], empty)
    view = (installed.parent / "view" / "page" / "view.js").read_text()
    assert view[:200] in (empty / "out" / "replay.html").read_text()
