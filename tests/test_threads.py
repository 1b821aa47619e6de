"""The thread default (main_env/threads.py): applied at import, only where the user set
no thread variable; the project's own variable checked."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from main_env.errors import ConfigError
from main_env.threads import (
    APPLIED_VARIABLE,
    SPIN_COUNT,
    THREAD_VARIABLES,
    THREADS_VARIABLE,
    parse_threads,
    thread_settings,
)


def _clean(**extra) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in (*THREAD_VARIABLES, THREADS_VARIABLE, APPLIED_VARIABLE)}
    env.update(extra)
    return env


def _child(code: str, **extra) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=_clean(**extra),
                          capture_output=True, text=True, timeout=120)


def test_default_only_without_a_user_setting():
    assert thread_settings({}) == {"GOMP_SPINCOUNT": SPIN_COUNT}
    for v in THREAD_VARIABLES:
        assert thread_settings({v: "2"}) == {}, v
    assert thread_settings({THREADS_VARIABLE: "3"}) == {
        "GOMP_SPINCOUNT": SPIN_COUNT, "OMP_NUM_THREADS": "3", "MKL_NUM_THREADS": "3"}
    # a user's thread variable wins over the project's own
    assert thread_settings({THREADS_VARIABLE: "3", "OMP_NUM_THREADS": "2"}) == {}


@pytest.mark.parametrize("bad", ["0", "-1", "two", "1.5", ""])
def test_bad_thread_count_is_refused(bad):
    with pytest.raises(ConfigError, match=f"{THREADS_VARIABLE}=.*positive integer"):
        thread_settings({THREADS_VARIABLE: bad})
    with pytest.raises(ConfigError, match="positive integer"):
        parse_threads(bad)


def test_import_applies_it_before_torch_loads():
    code = ("import os, main_env, torch; print(os.environ.get('GOMP_SPINCOUNT'), "
            "torch.get_num_threads())")
    out = _child(code)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == SPIN_COUNT
    out = _child(code, MAIN_ENV_THREADS="1")
    assert out.stdout.split() == [SPIN_COUNT, "1"], out.stderr
    out = _child(code, OMP_NUM_THREADS="1")  # the user's choice: nothing added
    assert out.stdout.split() == ["None", "1"], out.stderr


def test_torch_imported_first_still_gets_the_count():
    out = _child("import torch, main_env; print(torch.get_num_threads())",
                 MAIN_ENV_THREADS="1")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1"]


def test_a_child_tells_the_inherited_default_from_a_user_setting():
    # the parent's default is in the child's environment; the child's own request wins
    parent = _child("import os, main_env; print(os.environ['" + APPLIED_VARIABLE + "'])",
                    MAIN_ENV_THREADS="2")
    inherited = dict(kv.split("=") for kv in parent.stdout.strip().split(","))
    assert inherited["OMP_NUM_THREADS"] == "2"
    out = _child("import main_env, torch; print(torch.get_num_threads())",
                 **inherited, **{APPLIED_VARIABLE: parent.stdout.strip()},
                 MAIN_ENV_THREADS="1")
    assert out.stdout.split() == ["1"], out.stderr


def test_bad_setting_fails_the_import_with_its_name():
    out = _child("import main_env", MAIN_ENV_THREADS="0")
    assert out.returncode != 0
    assert "MAIN_ENV_THREADS='0'" in out.stderr and "positive integer" in out.stderr
