"""How many threads live MAIN uses, and how they wait: one default, applied at import.

PyTorch's Linux CPU build runs on OpenMP (GNU libgomp), whose idle threads spin on a core
for up to 300,000 iterations before they sleep. Two processes that each run MAIN on every
core then spend most of their time spinning against each other (12-18x slower each, on 2
cores, benchmarks/results-threads.md). The project's default, applied once when
``main_env`` is imported and only where the user has set none of ``THREAD_VARIABLES``:

- ``GOMP_SPINCOUNT=5000``: idle threads spin briefly, then sleep, so processes on the same
  cores share them; one process alone keeps every core and most of its speed (sleeping at
  once, ``OMP_WAIT_POLICY=PASSIVE``, costs a process alone as much as one thread does).

``MAIN_ENV_THREADS=k`` (a positive integer) also gives each process ``k`` threads
(``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS``), for many processes side by side; a bad value
is refused at import. Any of ``THREAD_VARIABLES`` set by the user wins over both: the
project then changes nothing. What the default adds is recorded in ``APPLIED_VARIABLE``,
so a child process tells the project's settings from the user's.

OpenMP reads these variables when torch loads it, so they take effect only where
``main_env`` is imported before ``torch`` (the ``main-env`` command, the tests, and any
script that imports the package first); ``torch.set_num_threads`` changes the count later.
"""
from __future__ import annotations

import os
import sys

from main_env.errors import ConfigError

#: Variables that, when the user sets any, leave threading entirely to them.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OMP_WAIT_POLICY", "MKL_NUM_THREADS",
                    "GOMP_SPINCOUNT")
#: Where the default records what it added (names and values), for child processes.
APPLIED_VARIABLE = "_MAIN_ENV_THREADS_APPLIED"
#: libgomp's spin before an idle thread sleeps (its own default: 300,000).
SPIN_COUNT = "5000"
#: The project's own setting: threads per process.
THREADS_VARIABLE = "MAIN_ENV_THREADS"


def parse_threads(value: str, what: str = THREADS_VARIABLE) -> int:
    """The positive thread count ``value`` names; ConfigError naming ``what`` otherwise."""
    try:
        k = int(str(value).strip())
    except ValueError:
        k = 0
    if k < 1 or str(value).strip() != str(k):
        raise ConfigError(f"{what}={value!r} is not a thread count: expected a positive "
                          f"integer (e.g. {what}=1), or leave it unset for the default "
                          f"(every core, idle threads spinning briefly)")
    return k


def thread_settings(environ: dict) -> dict[str, str]:
    """The variables the default adds to ``environ`` (nothing where the user set one of
    ``THREAD_VARIABLES``); ConfigError for a bad ``MAIN_ENV_THREADS``."""
    own = environ.get(THREADS_VARIABLE)
    k = parse_threads(own) if own is not None else None
    ours = dict(kv.split("=", 1) for kv in environ.get(APPLIED_VARIABLE, "").split(",")
                if "=" in kv)
    if any(v in environ and ours.get(v) != environ[v] for v in THREAD_VARIABLES):
        return {}
    out = {"GOMP_SPINCOUNT": SPIN_COUNT}
    if k is not None:
        out.update(OMP_NUM_THREADS=str(k), MKL_NUM_THREADS=str(k))
    return out


def apply_default() -> dict[str, str]:
    """Add the default's variables to this process's environment (once, at import); if
    torch is already imported, also set its thread count where ``MAIN_ENV_THREADS`` asks
    (its wait policy can no longer change). Returns what was added."""
    added = thread_settings(os.environ)
    if added:
        for v in THREAD_VARIABLES:  # set here only by an inherited default of ours
            if v not in added:
                os.environ.pop(v, None)
        os.environ.update(added)
        os.environ[APPLIED_VARIABLE] = ",".join(f"{k}={v}" for k, v in added.items())
    if "torch" in sys.modules and "OMP_NUM_THREADS" in added:
        sys.modules["torch"].set_num_threads(int(added["OMP_NUM_THREADS"]))
    return added
