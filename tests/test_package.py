"""The package namespace: its public names load on first use, and importing it alone loads no torch."""

import subprocess
import sys

import sb3_crowdswitch


def test_public_names_resolve_to_their_modules_objects():
    assert sorted(sb3_crowdswitch.__all__) == sorted(sb3_crowdswitch._SOURCES)
    for name, source in sb3_crowdswitch._SOURCES.items():
        module = __import__(source, fromlist=[name])
        assert getattr(sb3_crowdswitch, name) is getattr(module, name)
        assert name in dir(sb3_crowdswitch)
    try:
        sb3_crowdswitch.no_such_name  # noqa: B018
    except AttributeError as error:
        assert "no_such_name" in str(error)
    else:
        raise AssertionError("an unknown name must raise AttributeError")


def test_importing_the_package_or_its_plots_loads_no_torch_but_registers_the_envs():
    code = (
        "import sys, gymnasium as gym, sb3_crowdswitch, sb3_crowdswitch.plots; "
        "gym.make('crowdsim/CircleCrossing-v0'); "
        "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))"
    )
    result = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True)
    assert result.stdout.strip() == "[]"
