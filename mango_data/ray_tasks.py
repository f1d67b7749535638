"""Running independent jobs as Ray tasks (used by `mango-data convert --recipe PATTERN --executor ray` and
`mango-learn sweep`): a local ``ray.init()`` or an existing cluster, one task per job with its resource request,
results handed back as they finish, and a task whose worker died reported instead of raised."""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

from mango_data.errors import MangoError

FORWARDED_ENV = ("MUJOCO_GL", "MANGO_OFFLINE", "OMP_NUM_THREADS")  # what the workers should see as the caller does


def run_on_ray(
    fn: Callable[..., dict],
    jobs: Sequence[Any],
    done: Callable[[dict], None],
    failed: Callable[[Any, str], dict],
    *,
    cpus: float = 1.0,
    gpus: float = 0.0,
    address: str | None = None,
    extra_args: tuple = (),
) -> None:
    """``done(fn(job, *extra_args))`` for every job, each a Ray task asking for ``cpus`` / ``gpus``; a task that dies
    (its worker killed, out of memory) gives ``done(failed(job, message))``. Uses a running Ray if there is one,
    else starts one (at ``address``, or locally) and shuts it down at the end."""
    try:
        import ray
    except ImportError:
        raise MangoError("Ray is needed for this: pip install 'mango[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        env = {"MUJOCO_GL": "egl", **{k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}}
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env})
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise MangoError(f"Ray at {address or 'a local instance'}: {str(e).splitlines()[0]}") from None
    remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=0)(fn)
    try:
        pending = {remote.remote(job, *extra_args): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except ray.exceptions.RayError as e:
                    result = failed(job, str(e).splitlines()[0])
                done(result)
    finally:
        if started_here:
            ray.shutdown()
