"""The default persistent compilation cache: where it lives, what it leaves alone, and that a
second process (or two at once) loads what the first wrote."""
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from splatreg import compile_cache as cc

#: cache settings of the test session (conftest) or the user that the child processes drop
_DROP = ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
         "JAX_COMPILATION_CACHE_MAX_SIZE", "JAX_ENABLE_COMPILATION_CACHE", "XDG_CACHE_HOME",
         cc.ENV_DIR, cc.ENV_MIN_COMPILE)

# Imports splatreg (before jax, or after it with argv[1] == "jax-first"), jits four small
# distinct programs and prints the cache folder, threshold and bound JAX uses and the
# persistent-cache hits.
_CHILD = """
import json, sys
if sys.argv[1] == "jax-first":
    import jax
import splatreg
import jax, jax.numpy as jnp
from jax import monitoring
hits = []
monitoring.register_event_listener(
    lambda e, **kw: hits.append(e) if e == "/jax/compilation_cache/cache_hits" else None)
for k in range(4):
    jax.jit(lambda x, k=k: jnp.sin(x) * (k + 2.0) + jnp.cos(x))(jnp.ones(8)).block_until_ready()
c = jax.config
print(json.dumps({"dir": c.jax_compilation_cache_dir, "hits": len(hits),
                  "min_s": c.jax_persistent_cache_min_compile_time_secs,
                  "max_bytes": c.jax_compilation_cache_max_size}))
"""


# --------------------------------------------------------------------------- folder resolution


def test_xdg_cache_home_when_set_and_absolute():
    assert cc.cache_root({"XDG_CACHE_HOME": "/xdg", "HOME": "/h"}) == Path("/xdg/splatreg")


def test_home_cache_when_xdg_unset_or_relative():
    assert cc.cache_root({"HOME": "/h"}) == Path("/h/.cache/splatreg")
    assert cc.cache_root({"XDG_CACHE_HOME": "rel/dir", "HOME": "/h"}) == Path("/h/.cache/splatreg")


def test_env_override_moves_it(monkeypatch):
    env = {"XDG_CACHE_HOME": "/xdg", "HOME": "/h"}
    assert cc.cache_root({**env, cc.ENV_DIR: "/elsewhere/c"}) == Path("/elsewhere/c")
    monkeypatch.setenv("HOME", "/home/u")
    assert cc.cache_root({cc.ENV_DIR: "~/c"}) == Path("/home/u/c")


@pytest.mark.parametrize("value", ["off", "OFF", "0", "false", "no", "none", " Off "])
def test_env_off_disables_it(value):
    assert cc.cache_root({cc.ENV_DIR: value, "HOME": "/h"}) is None


def test_relative_override_is_rejected_never_the_working_folder():
    with pytest.raises(ValueError, match="absolute path"):
        cc.cache_root({cc.ENV_DIR: "cache", "HOME": "/h"})
    with pytest.raises(ValueError, match="absolute path"):
        cc.enable_compile_cache("relative/cache")


def test_machine_tag_is_a_stable_folder_name():
    tag = cc.machine_tag()
    assert tag == cc.machine_tag() and "/" not in tag and len(tag.rsplit("-", 1)[1]) == 8


@pytest.fixture
def jax_cache_dir():
    """Restores the session's ``jax_compilation_cache_dir`` after the test."""
    before = jax.config.jax_compilation_cache_dir
    yield
    jax.config.update("jax_compilation_cache_dir", before)


def test_a_folder_the_user_configured_for_jax_is_left_alone(tmp_path, jax_cache_dir,
                                                            monkeypatch):
    monkeypatch.setenv(cc.ENV_DIR, str(tmp_path / "ours"))
    jax.config.update("jax_compilation_cache_dir", str(tmp_path / "users"))
    assert cc.enable_compile_cache() == tmp_path / "users"
    assert jax.config.jax_compilation_cache_dir == str(tmp_path / "users")
    assert not (tmp_path / "ours").exists()


# --------------------------------------------------------------------------- fresh processes


def _env(tmp_path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _DROP}
    env.update(HOME=str(tmp_path / "home"), XDG_CACHE_HOME=str(tmp_path / "xdg"), **extra)
    return env


def _spawn(tmp_path, order="splatreg-first", **extra):
    cwd = tmp_path / "cwd"
    cwd.mkdir(exist_ok=True)
    return subprocess.Popen([sys.executable, "-c", _CHILD, order], cwd=cwd,
                            env=_env(tmp_path, **extra), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _result(proc) -> dict:
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert "persistent compilation cache" not in err.lower(), err  # no read / write errors
    return json.loads(out.strip().splitlines()[-1])


def _child(tmp_path, order="splatreg-first", **extra) -> dict:
    return _result(_spawn(tmp_path, order, **extra))


def _assert_cwd_empty(tmp_path):
    assert list((tmp_path / "cwd").iterdir()) == []


def test_second_process_loads_what_the_first_wrote(tmp_path):
    folder = tmp_path / "xdg" / "splatreg" / cc.machine_tag()
    first = _child(tmp_path, SPLATREG_CACHE_MIN_COMPILE_SECS="0")  # settings via environment
    assert first["dir"] == str(folder) and first["hits"] == 0 and first["min_s"] == 0
    assert len(list(folder.glob("*-cache"))) >= 4
    second = _child(tmp_path, "jax-first", SPLATREG_CACHE_MIN_COMPILE_SECS="0")  # jax.config
    assert second["dir"] == str(folder) and second["hits"] >= 4
    assert not (tmp_path / "home").exists()
    _assert_cwd_empty(tmp_path)


def test_two_processes_fill_one_cache_at_once(tmp_path):
    procs = [_spawn(tmp_path, order, SPLATREG_CACHE_MIN_COMPILE_SECS="0")
             for order in ("splatreg-first", "jax-first")]
    results = [_result(p) for p in procs]
    folder = tmp_path / "xdg" / "splatreg" / cc.machine_tag()
    assert all(r["dir"] == str(folder) for r in results)
    assert _child(tmp_path, SPLATREG_CACHE_MIN_COMPILE_SECS="0")["hits"] >= 4
    _assert_cwd_empty(tmp_path)


def test_default_threshold_and_size_bound_reach_jax(tmp_path):
    r = _child(tmp_path)
    assert r["min_s"] == cc.DEFAULT_MIN_COMPILE_SECS and r["max_bytes"] == cc.DEFAULT_MAX_BYTES
    r = _child(tmp_path, "jax-first")
    assert r["min_s"] == cc.DEFAULT_MIN_COMPILE_SECS and r["max_bytes"] == cc.DEFAULT_MAX_BYTES


def test_user_jax_folder_and_off_in_a_fresh_process(tmp_path):
    users = tmp_path / "users"
    r = _child(tmp_path, JAX_COMPILATION_CACHE_DIR=str(users),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    assert r["dir"] == str(users) and r["min_s"] == 0 and r["max_bytes"] == -1  # theirs, as set
    assert list(users.glob("*-cache"))
    assert _child(tmp_path, SPLATREG_CACHE_DIR="off")["dir"] is None
    assert not (tmp_path / "xdg").exists()
    _assert_cwd_empty(tmp_path)


def test_bad_setting_warns_and_leaves_the_cache_off(tmp_path):
    code = "import os, splatreg; print(os.environ.get('JAX_COMPILATION_CACHE_DIR'))"
    r = subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True,
                       text=True, env=_env(tmp_path, SPLATREG_CACHE_DIR="rel/cache"),
                       cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "None"
    assert "persistent compilation cache off" in r.stderr and "absolute path" in r.stderr


# --------------------------------------------------------------------------- splatreg warmup


def test_warmup_builds_the_demo_and_align_programs(capsys):
    if jax.config.jax_compilation_cache_dir is None:
        pytest.skip("the test session runs without a persistent cache (warmup would use ~)")
    from splatreg import cli

    # programs an earlier test of this worker compiled in-process would not reach XLA again
    jax.clear_caches()
    assert cli.main(["warmup", "--sizes", "1500", "--json"]) == 0
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert report["cache_dir"] == jax.config.jax_compilation_cache_dir  # the session's, kept
    (case,) = report["cases"]
    assert case["n"] == 1500 and case["transform"] == "se3" and case["programs"] > 0
    assert case["loaded"] + case["written"] + case["not_cached"] == case["programs"]
    assert "demo + align, 1,500 Gaussians, se3 ... done" in err
