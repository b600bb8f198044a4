"""The recipes ship with the package: a built wheel, installed without the source tree, reads every recipe.

The slow test builds the wheel from a copy of the checkout, installs it (no dependencies, no index) into a
fresh virtual environment that sees the project venv's site-packages only as a plain path (its ``.pth`` files,
the editable install's among them, are not run), and runs the installed package from an empty folder:
``crowdswitch reproduce --preset quick --check --with-online-agents`` (every recipe read, the plan printed,
nothing trained) and ``python -m sb3_crowdswitch.zoo train --help``. The fast tests check the lookup order of
:func:`sb3_crowdswitch.recipes.zoo_dir` in this checkout.
"""

import os
import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

from sb3_crowdswitch import recipes

ROOT = Path(__file__).resolve().parents[1]
#: what the wheel is built from (the rest of the checkout -- venv, caches, results -- stays behind)
SOURCE = ("pyproject.toml", "README.md", "envs", "sb3_crowdswitch", "zoo")
CHECK = """
import sys, sb3_crowdswitch
from sb3_crowdswitch import recipes
print(sb3_crowdswitch.__file__)
print(recipes.zoo_dir())
for name, path in recipes.check_recipes().items():
    print(name, path)
print(sorted(recipes.preset("quick")["scenario_options"]))
"""


def test_zoo_dir_in_a_checkout_reads_the_repository_folder(monkeypatch):
    monkeypatch.delenv(recipes.ZOO_ENV, raising=False)
    if recipes._installed_dir() is None:  # an editable install: the package data package is not importable
        assert recipes.zoo_dir() == ROOT / "zoo"
    found = recipes.check_recipes()
    assert set(found) == set(recipes.RECIPE_FILES)
    assert all(path.is_file() for path in found.values())


def test_zoo_dir_override_and_its_errors(monkeypatch, tmp_path):
    shutil.copytree(ROOT / "zoo", tmp_path / "zoo")
    monkeypatch.setenv(recipes.ZOO_ENV, str(tmp_path / "zoo"))
    assert recipes.zoo_dir() == tmp_path / "zoo"
    (tmp_path / "zoo" / "hyperparams" / "sac.yml").write_text("- not a mapping\n")
    with pytest.raises(ValueError, match="must hold a mapping"):
        recipes.check_recipes()
    monkeypatch.setenv(recipes.ZOO_ENV, str(tmp_path / "missing"))
    with pytest.raises(FileNotFoundError, match="is not a folder"):
        recipes.zoo_dir()


def test_every_shipped_recipe_is_package_data():
    # the wheel's file list comes from pyproject's package-data globs: every recipe must match one
    shipped = {str(p.relative_to(ROOT / "zoo")) for p in (ROOT / "zoo").glob("*/*.yml")}
    assert shipped == set(recipes.RECIPE_FILES)


@pytest.mark.slow
def test_installed_wheel_reads_every_recipe(tmp_path):
    source = tmp_path / "source"
    source.mkdir()
    for name in SOURCE:
        if (ROOT / name).is_dir():
            shutil.copytree(
                ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info")
            )
        else:
            shutil.copy2(ROOT / name, source / name)
    pip = [sys.executable, "-m", "pip"]
    build = [
        *pip,
        "wheel",
        str(source),
        "--no-deps",
        "--no-build-isolation",
        "-q",
        "-w",
        str(tmp_path / "dist"),
    ]
    subprocess.run(build, check=True, capture_output=True, timeout=300)
    (wheel,) = (tmp_path / "dist").glob("sb3_crowdswitch-*.whl")

    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(
        subprocess.run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout.strip()
    )
    # the project venv's packages (torch, SB3, rl_zoo3, ...) as a plain path, after the fresh venv's own
    (site / "project_site.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    # --target: pip writes into the fresh venv only (it must not see, let alone replace, the editable install)
    install = [*pip, "install", "--no-deps", "--no-index", "-q", "--target", str(site), str(wheel)]
    subprocess.run(install, check=True, capture_output=True, timeout=300)

    run_dir = tmp_path / "elsewhere"
    run_dir.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", recipes.ZOO_ENV)}
    installed = dict(cwd=run_dir, env=env, capture_output=True, text=True, timeout=300)
    done = subprocess.run([python, "-c", CHECK], **installed)
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.splitlines()
    assert lines[0].startswith(str(site)), f"imported {lines[0]}, not the installed copy"
    assert lines[1] == str(site / "sb3_crowdswitch" / "zoo_recipes")
    assert len(lines) == 2 + len(recipes.RECIPE_FILES) + 1
    assert "circle_crossing" in lines[-1]

    # `crowdswitch reproduce --preset quick --check --with-online-agents`: the installed command reads every recipe
    # the run and the shielded-agents stage use, builds their tasks and prints the plan, without training
    reproduce = [python, "-m", "sb3_crowdswitch.cli", "reproduce", "--out", "out", "--preset", "quick"]
    done = subprocess.run([*reproduce, "--check", "--with-online-agents"], **installed)
    assert done.returncode == 0, done.stderr[-3000:]
    plan = done.stdout
    assert (
        f"{len(recipes.RECIPE_FILES)} recipe files read from {site / 'sb3_crowdswitch' / 'zoo_recipes'}"
        in plan
    )
    for task in (
        "dataset crowdsim/SquareCrossing-v0",
        "awac seed",
        "flow paper seed",
        "eval circle_crossing",
    ):
        assert f"to run  {task}" in plan, plan[-3000:]
    assert all(f"to run  train {algo}" in plan for algo in ("ppo", "sac", "tqc")), plan[-3000:]
    assert not (run_dir / "out").exists()  # nothing ran
    done = subprocess.run([python, "-m", "sb3_crowdswitch.zoo", "train", "--help"], **installed)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "--conf-file" in done.stdout
