"""Cold start of the compiled kernels: the first run of a process that compiles them, against
one that loads them from numba's on-disk cache.

Run as ``python benchmarks/bench_jit.py``; :func:`run` returns the numbers. Each case is a
fresh interpreter that imports lf_env and safety_filters and takes a few shielded steps of
the native vector env (every kernel of the world, the controller, the shield and the QP),
with ``NUMBA_CACHE_DIR`` pointing at an empty folder (``cold``: everything compiles and is
written to the cache) and then at the same folder again (``cached``). ``import_s`` is the
imports alone, ``first_steps_s`` the reset and the steps that compile or load the kernels.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

_CODE = """
import json, time
t0 = time.perf_counter()
import numpy as np
from lf_env import FormationController
from lf_env.gym_env import LeaderFollowerVectorEnv
from safety_filters import RiskAwareMondrianCP, VectorSafetyFilterWrapper
t1 = time.perf_counter()
cp = RiskAwareMondrianCP.from_quantiles((0.1, 0.45), (0.01, 0.10, 0.45), [0.2, 0.1, 0.05], 0.12)
env = VectorSafetyFilterWrapper(LeaderFollowerVectorEnv(num_envs=4), calibration=cp)
policy = FormationController.from_config(env.unwrapped.config)
obs, _ = env.reset(seed=0)
for _ in range(3):
    obs, *_ = env.step(policy(obs))
t2 = time.perf_counter()
print(json.dumps({"import_s": t1 - t0, "first_steps_s": t2 - t1}))
"""


def _case(cache_dir: str) -> dict:
    env = {**os.environ, "NUMBA_CACHE_DIR": cache_dir}
    done = subprocess.run(
        [sys.executable, "-c", _CODE], env=env, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout)


def run(quick: bool = False) -> dict:
    """Cold and cached start-up times (s) and their ratio."""
    with tempfile.TemporaryDirectory() as cache:
        cold = _case(cache)
        cached = min((_case(cache) for _ in range(1 if quick else 3)), key=sum_of)
    out = {f"cold_{k}": v for k, v in cold.items()}
    out.update({f"cached_{k}": v for k, v in cached.items()})
    out["cold_over_cached"] = sum_of(cold) / sum_of(cached)
    return out


def sum_of(case: dict) -> float:
    """Import and first steps together, s."""
    return case["import_s"] + case["first_steps_s"]


def main() -> None:
    for key, value in run().items():
        print(f"{key:28s} {value:10.3f}")


if __name__ == "__main__":
    main()
