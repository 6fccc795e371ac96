"""Configs are found one way (core.paths): an override, a checkout, a regular install, from any directory."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from core.errors import ConfigError
from core.paths import CHECKOUT_CONFIGS, ENV_VAR, _resolve, config_dir, find_config

ROOT = Path(__file__).resolve().parents[2]


def _python(code: str, cwd: Path, **env: str) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != ENV_VAR} | env
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=full_env, capture_output=True, text=True,
                          timeout=120)


def test_the_checkout_configs_by_default() -> None:
    if not os.environ.get(ENV_VAR):
        assert config_dir() == CHECKOUT_CONFIGS and (config_dir() / "rig.toml").is_file()


def test_every_package_uses_the_one_resolver() -> None:
    from analysis import cli_characterize
    from drivers import dbc, rig_config
    from runtime import cli_run

    assert rig_config.CONFIG_DIR == config_dir()
    assert dbc.DEFAULT_DBC == config_dir() / "quakeloop.dbc"
    assert cli_characterize.DAMPER_DIR == config_dir() / "dampers"
    assert cli_run.CONTROLLERS_DIR == config_dir() / "controllers"
    sources = [p for pkg in ("core", "runtime", "drivers", "sim_plant", "fis", "analysis")
               for p in (ROOT / pkg).rglob("*.py") if p.name != "paths.py"]
    offenders = [str(p.relative_to(ROOT)) for p in sources if '"configs"' in p.read_text()]
    assert offenders == [], f"configs found outside core.paths in {offenders}"


def test_an_override_directory_is_used_and_a_missing_one_refused(tmp_path: Path) -> None:
    lab = tmp_path / "lab_configs"
    shutil.copytree(CHECKOUT_CONFIGS, lab, ignore=shutil.ignore_patterns("pki"))
    text = (lab / "systems" / "miso.toml").read_text()
    (lab / "systems" / "lab_frame.toml").write_text(text.replace('name = "miso"', 'name = "lab_frame"'))
    code = ("from sim_plant.plant import load_system; from drivers.rig_config import load_rig; "
            "print(load_system('lab_frame').name, load_rig('configs/rig.toml').path)")
    proc = _python(code, tmp_path, **{ENV_VAR: str(lab)})
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["lab_frame", str(lab / "rig.toml")]
    with pytest.raises(ConfigError, match=f"{ENV_VAR}=.*not a directory"):
        _resolve(str(tmp_path / "nowhere"))


def test_configs_found_from_another_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert find_config("configs/rig.toml") == config_dir() / "rig.toml"
    assert find_config("systems/miso.toml") == config_dir() / "systems" / "miso.toml"
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "rig.toml").write_text("name = 'mine'\n")
    assert find_config("configs/rig.toml") == Path("configs/rig.toml")  # the user's own file wins
    assert find_config("nothing_here.toml") == Path("nothing_here.toml")  # left for the caller's error


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_regular_install_finds_its_configs_without_the_checkout(tmp_path: Path) -> None:
    """Build the wheel, install it (no editable finder) into a fresh venv and load configs from elsewhere."""
    wheel_dir, venv = tmp_path / "wheel", tmp_path / "venv"
    pip = [sys.executable, "-m", "pip"]
    build = subprocess.run([*pip, "wheel", str(ROOT), "--no-deps", "-q", "-w", str(wheel_dir)], capture_output=True,
                           text=True, timeout=400)
    assert build.returncode == 0, build.stderr[-2000:]
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    vpy = venv / "bin" / "python"
    purelib = subprocess.run([vpy, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # the dependencies come from this environment's site-packages (a .pth line adds the folder only: the
    # editable install's own finder there is not loaded)
    Path(purelib, "deps.pth").write_text(site.getsitepackages()[0] + "\n")
    inst = subprocess.run([*pip, "--python", str(vpy), "install", "--no-deps", "-q", *wheel_dir.glob("*.whl")],
                          capture_output=True, text=True, timeout=300)
    assert inst.returncode == 0, inst.stderr[-2000:]
    code = ("import core.paths, sim_plant; from drivers.rig_config import load_rig; "
            "from sim_plant.plant import load_system; rig = load_rig('configs/rig.toml'); "
            "print(core.paths.config_dir(), sim_plant.__file__, load_system(rig.system_path).name)")
    proc = subprocess.run([vpy, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={k: v for k, v in os.environ.items() if k not in (ENV_VAR, "PYTHONPATH")})
    assert proc.returncode == 0, proc.stderr
    found, package, system = proc.stdout.split()
    assert Path(found) == venv / "share" / "quakeloop" / "configs" and system == "miso"
    assert Path(package).is_relative_to(venv)
