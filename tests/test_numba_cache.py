"""Compiled kernels are cached per source digest, so an edited module never runs stale code."""

from __future__ import annotations

import os
import subprocess
import sys


def _cache_dir(env_extra: dict[str, str]) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(env_extra)
    code = "import octopilot, numba; print(numba.config.CACHE_DIR)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                       check=True)
    return r.stdout.strip()


def test_cache_folder_is_named_after_the_sources(tmp_path):
    from octopilot._numba_cache import _digest

    got = _cache_dir({"OCTOPILOT_CACHE": str(tmp_path)})
    assert got == str(tmp_path / "numba" / _digest())
    assert (tmp_path / "numba" / _digest()).is_dir()
    assert _digest() == _digest() and len(_digest()) == 16


def test_the_users_numba_cache_dir_wins(tmp_path):
    mine = str(tmp_path / "mine")
    assert _cache_dir({"NUMBA_CACHE_DIR": mine, "OCTOPILOT_CACHE": str(tmp_path)}) == mine
