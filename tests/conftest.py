import os
import subprocess
import sys

import pytest


def run_rivc(*args, timeout=300, check=True):
    """Run the installed ``rivc`` command (as ``python -m rivc.cli``) in a subprocess."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-m", "rivc.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout, env=env)
    if check and proc.returncode != 0:
        raise AssertionError(f"rivc {' '.join(map(str, args))} exited {proc.returncode}:\n"
                             f"{proc.stdout}\n{proc.stderr}")
    return proc


@pytest.fixture
def rivc():
    return run_rivc


@pytest.fixture(autouse=True, scope="session")
def _rivc_cache(tmp_path_factory):
    """The tests' compiled update steps go to a folder of this session, not the user's; the
    workers of one ``pytest -n N`` session share it (a step compiled by one is loaded by the
    others, as two runs on one machine share theirs)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the session's folder, above each worker's own
    cache = root / "rivc-cache"
    cache.mkdir(exist_ok=True)
    os.environ.setdefault("RIVC_CACHE_DIR", str(cache))


