"""What importing mole_jax does to the process (float64, nothing else) and what
`mole_jax.setup` does (the compilation cache, equinox's error mode, one CPU device per
core), keeping what the user chose (docs/process.md).

The import and setup checks run in fresh subprocesses: this test process was set up by
``tests/conftest.py``.
"""

import json
import os
import subprocess
import sys

import pytest

import mole_jax
from mole_jax import _cache

# Prints, as one JSON line, the process's state after ``import mole_jax`` and, with
# ``setup``, after ``mole_jax.setup(**json.loads(argv[2]))``.
SCRIPT = r"""
import json, os, sys

import mole_jax
import jax
from mole_jax import _cache


def state():
    return {
        "cache_dir": jax.config.jax_compilation_cache_dir,
        "eqx_env": os.environ.get("EQX_ON_ERROR"),
        "eqx_mode": _cache.eqx_on_error(),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "num_cpu_devices": jax.config.jax_num_cpu_devices,
        "x64": jax.config.jax_enable_x64,
    }


out = {"import": state()}
if sys.argv[1] == "setup":
    out["returned"] = mole_jax.setup(**json.loads(sys.argv[2]))
    out["setup"] = state()
out["devices"] = len(jax.devices("cpu"))
print(json.dumps(out))
"""

_DROP = ("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "JAX_NUM_CPU_DEVICES", "EQX_ON_ERROR",
         "MOLE_JAX_", "XLA_FLAGS")  # fmt: skip


def _run(tmp_path, what="import", kwargs=None, **env) -> dict:
    full = {k: v for k, v in os.environ.items() if not k.startswith(_DROP)}
    full.update(env, XDG_CACHE_HOME=str(tmp_path / "xdg"), JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-c", SCRIPT, what, json.dumps(kwargs or {})],
        env=full,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_import_changes_float64_only_and_setup_the_rest(tmp_path):
    alone = _run(tmp_path)
    assert alone["import"] == {
        "cache_dir": None,
        "eqx_env": None,
        "eqx_mode": "raise",  # equinox's own default
        "xla_flags": None,
        "num_cpu_devices": -1,  # JAX's own choice
        "x64": True,
    }
    assert alone["devices"] == 1
    assert not (tmp_path / "xdg").exists()  # nothing written either

    done = _run(tmp_path, "setup")
    cache = str(tmp_path / "xdg" / "mole_jax" / "jax")
    cores = len(os.sched_getaffinity(0))
    assert done["import"] == alone["import"]
    assert done["setup"]["cache_dir"] == cache and (tmp_path / "xdg" / "mole_jax" / "jax").is_dir()
    assert done["setup"]["eqx_env"] == "nan" and done["setup"]["eqx_mode"] == "nan"
    assert done["setup"]["num_cpu_devices"] == cores and done["devices"] == cores
    assert done["returned"] == {"cache_dir": cache, "eqx_on_error": "nan", "cpu_devices": cores}


@pytest.mark.slow
def test_setup_keeps_what_the_user_chose(tmp_path):
    mine = tmp_path / "mine"
    flags = "--xla_force_host_platform_device_count=3"
    got = _run(tmp_path, "setup", XLA_FLAGS=flags, EQX_ON_ERROR="raise",
               JAX_COMPILATION_CACHE_DIR=str(mine))  # fmt: skip
    assert got["import"]["xla_flags"] == flags and got["import"]["cache_dir"] == str(mine)
    assert got["setup"]["xla_flags"] == flags and got["devices"] == 3
    assert got["setup"]["cache_dir"] == str(mine)
    assert got["setup"]["eqx_mode"] == "raise"
    assert got["returned"]["cpu_devices"] is None
    assert not (tmp_path / "xdg").exists()
    # mole_jax's own variables, read by setup (not by the import).
    env = _run(tmp_path, "setup", MOLE_JAX_CPU_DEVICES="1", MOLE_JAX_CACHE_DIR="0")
    assert env["devices"] == 1 and env["setup"]["cache_dir"] is None
    assert not (tmp_path / "xdg").exists()


@pytest.mark.slow
def test_setup_arguments_and_none_leaves_each_part_alone(tmp_path):
    chosen = tmp_path / "chosen"
    got = _run(tmp_path, "setup", {"cache": str(chosen), "eqx_on_error": "off", "cpu_devices": 3})
    assert got["setup"]["cache_dir"] == str(chosen) and chosen.is_dir()
    assert got["setup"]["eqx_mode"] == "off" and got["devices"] == 3
    alone = _run(tmp_path, "setup", {"cache": None, "eqx_on_error": None, "cpu_devices": None})
    assert alone["setup"] == alone["import"] and alone["devices"] == 1
    assert alone["returned"] == {"cache_dir": None, "eqx_on_error": "raise", "cpu_devices": None}
    assert not (tmp_path / "xdg").exists()


@pytest.mark.parametrize(
    "kwargs, named",
    [
        ({"eqx_on_error": "loud"}, "eqx_on_error='loud'"),
        ({"eqx_on_error": "breakpoint"}, "eqx_on_error='breakpoint'"),
        ({"cpu_devices": 0}, "cpu_devices=0"),
        ({"cpu_devices": True}, "cpu_devices=True"),
        ({"cpu_devices": "4"}, "cpu_devices='4'"),
        ({"cache": 3}, "cache=3"),
        ({"cache": ""}, "cache=''"),
    ],
)
def test_bad_setup_arguments_are_refused_before_any_change(kwargs, named):
    before = (_cache.eqx_on_error(), os.environ.get("EQX_ON_ERROR"))
    with pytest.raises(ValueError, match=f"setup: {named}") as e:
        mole_jax.setup(**{"eqx_on_error": "raise", **kwargs})
    assert "not" in str(e.value)
    assert (_cache.eqx_on_error(), os.environ.get("EQX_ON_ERROR")) == before


def test_setup_is_public_and_documented():
    assert "setup" in mole_jax.__all__ and mole_jax.setup is _cache.setup
    with open(os.path.join(os.path.dirname(__file__), "..", "mkdocs.yml")) as f:
        assert "process.md" in f.read()
