"""Packaging guards: the repo folders map into the one import package ``tb3nav`` and never shadow the stdlib."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAPPED = {"platform": "tb3nav/platform", "envs": "tb3nav/envs", "modules": "tb3nav/modules",
          "recipes": "tb3nav/recipes"}


def test_platform_folder_has_no_init():
    # A platform/__init__.py at the repo root would shadow the standard-library `platform` module.
    assert not (ROOT / "platform" / "__init__.py").exists()


def test_stdlib_platform_and_torch_import_from_repo_root():
    code = "import platform, torch; platform.system(); import tb3nav.platform.algorithm; print(platform.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert str(ROOT / "platform") not in out.stdout  # the stdlib module, not our folder


@pytest.mark.parametrize("preset", [None, "ACTIVE"])
def test_recipes_make_idle_openmp_threads_sleep_before_torch_loads(preset):
    # libgomp reads OMP_WAIT_POLICY once, when torch loads it: the recipes package must set it before anything imports
    # torch, and must leave a value the caller chose alone (see recipes/__init__.py for the measured why).
    code = ("import os, sys; import tb3nav.recipes; "
            "assert 'torch' not in sys.modules, 'torch was imported before tb3nav.recipes set OMP_WAIT_POLICY'; "
            "import tb3nav.recipes.train; print(os.environ['OMP_WAIT_POLICY'])")
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if preset is not None:
        env["OMP_WAIT_POLICY"] = preset
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == (preset or "PASSIVE")


def test_code_imports_only_through_tb3nav():
    pattern = re.compile(r"^\s*(from|import)\s+(platform|envs|modules|recipes|conf)(\.|\s)", re.MULTILINE)
    offenders = []
    for folder in [*MAPPED, "tests"]:
        for path in (ROOT / folder).rglob("*.py"):
            for match in pattern.finditer(path.read_text()):
                line = match.group(0).strip()
                if line.startswith("import platform") and folder != "platform":
                    continue  # the stdlib module is fine
                offenders.append(f"{path.relative_to(ROOT)}: {line}")
    # `import platform` alone (stdlib) is allowed; `from platform.` / `import envs` etc. are not.
    offenders = [o for o in offenders if not o.endswith("import platform")]
    assert not offenders, offenders


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    wheels = list(out.glob("tb3nav-*.whl"))
    assert len(wheels) == 1
    return wheels[0]


def test_wheel_contains_every_python_folder(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = []
    for folder, target in MAPPED.items():
        for path in (ROOT / folder).rglob("*.py"):
            if "__pycache__" in path.parts:
                continue
            rel = path.relative_to(ROOT / folder).as_posix()
            if f"{target}/{rel}" not in names:
                missing.append(f"{folder}/{rel}")
    assert not missing, f"left out of the wheel: {missing}"
    # Config tree and env assets ship as package data.
    for path in (ROOT / "conf").rglob("*.yaml"):
        assert f"tb3nav/conf/{path.relative_to(ROOT / 'conf').as_posix()}" in names
    assert "tb3nav/envs/assets/stages.json" in names


def test_wheel_has_no_generic_top_level_packages(wheel):
    tops = {n.split("/")[0] for n in zipfile.ZipFile(wheel).namelist()}
    assert not tops & {"platform", "envs", "modules", "recipes", "conf"}, tops


def test_installed_wheel_imports_from_repo_root(wheel, tmp_path):
    # Install the wheel alone into a target folder and import from the repo root, where the folders named
    # `platform`, `envs`, ... sit on sys.path[0]: the wheel's `tb3nav.*` must win and stdlib `platform` must work.
    target = tmp_path / "site"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    code = (
        "import platform, sys; platform.system();"
        "import tb3nav.platform.algorithm as a, tb3nav.envs.stages as s;"
        "from importlib import resources;"
        "assert resources.files('tb3nav.conf').joinpath('config.yaml').is_file();"
        "print(a.__file__); print(s.load_stage(6).key)"
    )
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}
    # PYTHONPATH precedes site-packages and the editable install's finder, so the wheel's copy answers.
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert str(target) in out.stdout.splitlines()[0]


def test_constraints_pin_every_installed_requirement_inside_its_range():
    # make install takes constraints.txt (pip -c): each runtime, test, export and sweep requirement of pyproject.toml
    # must be pinned there to one version that its range allows, or a fresh install may train on other libraries.
    import tomllib

    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    wanted = [*project["dependencies"], *(r for extra in ("test", "export", "sweep")
                                          for r in project["optional-dependencies"][extra])]
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            name, _, version = line.partition("==")
            pins[canonicalize_name(name)] = version.strip()
    for text in wanted:
        requirement = Requirement(text)
        version = pins.get(canonicalize_name(requirement.name))
        assert version, f"constraints.txt pins no version of {requirement.name}"
        assert requirement.specifier.contains(version, prereleases=True), f"{requirement.name}=={version}: {text}"
