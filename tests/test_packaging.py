"""The agent configs live at the repository root (agent_configs/) and ship inside the installed
package as navsim_wajepa.agent_configs. Setuptools' editable finder and Hydra's plugin discovery
have broken each other before, so both a wheel and an editable install are made here into fresh
virtual environments, and a NAVSIM-style Hydra app composes ``agent=wa_jepa_agent`` in each through
the search-path plugin alone (no flags).

The fresh environments borrow this environment's third-party packages (hydra, omegaconf, pip,
setuptools) through a plain path entry, which Python does not scan for ``.pth`` files, so this
environment's own install of navsim-wajepa stays invisible there.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A Hydra app shaped like NAVSIM's run_pdm_score.py: its own config root with an `agent` group whose
# default is another agent, and nothing on the command line but `agent=wa_jepa_agent`.
NAVSIM_LIKE_APP = textwrap.dedent("""
    import sys
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from hydra.core.plugins import Plugins
    from hydra.plugins.search_path_plugin import SearchPathPlugin

    configs = Path(sys.argv[1])
    (configs / "agent").mkdir(parents=True, exist_ok=True)
    (configs / "agent" / "constant_velocity_agent.yaml").write_text("_target_: some.navsim.Agent\\n")
    (configs / "default_run_pdm_score.yaml").write_text("defaults:\\n  - agent: constant_velocity_agent\\n  - _self_\\n")
    plugins = [p.__name__ for p in Plugins.instance().discover(SearchPathPlugin)]
    with initialize_config_dir(config_dir=str(configs), version_base=None):
        cfg = compose(config_name="default_run_pdm_score", overrides=["agent=wa_jepa_agent"])
        tiny = compose(config_name="default_run_pdm_score", overrides=["agent=wa_jepa_agent_tiny"])
    import navsim_wajepa.agent_configs as package
    print(plugins, cfg.agent._target_, cfg.agent.config.encoder_arch, tiny.agent.config.encoder_arch, package.__file__)
""")


def _declared_packages() -> set:
    text = (ROOT / "pyproject.toml").read_text()
    block = re.search(r"^packages = \[(.*?)^\]", text, re.S | re.M)
    assert block, "pyproject.toml lists the packages under [tool.setuptools]"
    return set(re.findall(r'"([\w.]+)"', block.group(1)))


def test_every_package_of_the_tree_is_declared_in_pyproject():
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "navsim_wajepa").rglob("__init__.py")}
    found |= {"navsim_wajepa.agent_configs" + "".join("." + part for part in p.parent.relative_to(ROOT / "agent_configs").parts)
              for p in (ROOT / "agent_configs").rglob("__init__.py")}
    found |= {"hydra_plugins", "hydra_plugins.wajepa_searchpath"}
    assert found == _declared_packages()
    assert not (ROOT / "navsim_wajepa" / "agent_configs").exists(), "the agent configs live at the repository root"


def _fresh_venv(path: Path) -> Path:
    # no pip or setuptools of its own: those are borrowed too, so that the build backend is the one
    # this environment's install used
    venv.EnvBuilder(with_pip=False, symlinks=True).create(path)
    python = path / "bin" / "python"
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    # this environment's third-party packages, as a plain path entry (its .pth files are not run)
    Path(site, "borrowed_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return python


def _pip(python: Path, *args: str) -> None:
    result = subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation",
                             "--no-index", *args], capture_output=True, text=True, cwd=str(ROOT))
    assert result.returncode == 0, result.stdout + result.stderr


def _compose_in(python: Path, tmp_path: Path) -> str:
    result = subprocess.run([str(python), "-c", NAVSIM_LIKE_APP, str(tmp_path / "navsim_configs")],
                            capture_output=True, text=True, cwd=str(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    # built from a copy, so that setuptools' build/ folder never lands in (or goes stale in) the checkout
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, source / name)
    for name in ("navsim_wajepa", "agent_configs", "hydra_plugins"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path_factory.mktemp("wheel")
    result = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                             "-w", str(out), str(source)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    return next(out.glob("navsim_wajepa-*.whl"))


def test_the_wheel_ships_the_agent_configs_inside_the_package_and_the_plugin(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    assert "navsim_wajepa/agent_configs/agent/wa_jepa_agent.yaml" in names
    assert "navsim_wajepa/agent_configs/agent/wa_jepa_agent_tiny.yaml" in names
    assert "navsim_wajepa/configs/pretrain.yaml" in names
    assert "hydra_plugins/wajepa_searchpath/wajepa_searchpath_plugin.py" in names
    assert not any(name.startswith("agent_configs/") for name in names), "no top-level agent_configs package"


def test_wheel_install_composes_agent_wa_jepa_agent_through_the_plugin(wheel, tmp_path):
    python = _fresh_venv(tmp_path / "venv")
    _pip(python, str(wheel))
    out = _compose_in(python, tmp_path)
    assert "['WAJEPASearchPathPlugin'] navsim_wajepa.agent.agent.WAJEPAAgent vit_large vit_tiny" in out
    assert str(tmp_path / "venv") in out  # the configs came from the installed wheel


def test_editable_install_composes_agent_wa_jepa_agent_through_the_plugin(tmp_path):
    python = _fresh_venv(tmp_path / "venv")
    _pip(python, "-e", str(ROOT))
    out = _compose_in(python, tmp_path)
    assert "['WAJEPASearchPathPlugin'] navsim_wajepa.agent.agent.WAJEPAAgent vit_large vit_tiny" in out
    assert str(ROOT / "agent_configs") in out  # the configs are the checkout's own files
