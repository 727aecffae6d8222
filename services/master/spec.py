"""What the master derives from the config for the workers and the wire: the spec workers
need, the form every BC of the run takes, the largest valid result, and whether a result
fits the run.

A result's BC is checked against the run's form from its header alone. Only an init or
eval result's BC, which joins the archive, is inflated here (bounded by its shape, and it
must give exactly that shape): the master never uses a train result's BC but to compare
two copies of it (``services.master.verification``), and the archive inflates and checks
every BC it scores (docs/security.md).
"""

from __future__ import annotations

import time

from common import wire
from common.algorithm.tasks import Phase
from common.config import Config
from common.episodes.bc import make_recorder
from common.episodes.envs import Env
from common.episodes.policy import Policy
from common.episodes.rollout import env_from_config, policy_from_config
from common.episodes.setup import check_policy_size, reference_batch

__all__ = ["bc_form", "make_spec", "misfit", "result_bytes"]


def make_spec(config: Config, env: Env | None = None) -> tuple[wire.Spec, Policy]:
    """The experiment spec workers need (config, θ length, reference batch)."""
    env = env or env_from_config(config)
    check_policy_size(config, env)
    ref = reference_batch(config, env)
    policy = policy_from_config(config, env, ref)
    spec = wire.Spec(
        run=config.run.run_id,
        config=config.to_dict(),
        num_params=policy.num_params,
        ref_batch=None if ref is None else wire.pack_array(ref, compress=True),
        created=time.time(),
        bc_form=bc_form(config, env).describe(),
    )
    return spec, policy


def bc_form(config: Config, env: Env) -> wire.BcForm:
    """What every BC of this run looks like (dtype, width, most rows), from a reset env."""
    novelty = config.novelty
    recorder = make_recorder(
        novelty.bc, env, config.env.timestep_limit, novelty.trajectory_points, novelty.bc_custom
    )
    recorder.reset(env, env.reset(0))
    return wire.BcForm.of(recorder.result(), config.env.timestep_limit)


def result_bytes(form: wire.BcForm) -> int:
    """The most bytes a valid Result of a run with this BC form can take."""
    return form.max_packed_bytes() + 4096


def misfit(result: wire.Result, job: wire.Job, form: wire.BcForm | None) -> str | None:
    """Why a result of job does not fit the run (its BC checked against form, if any), or None."""
    if result.generation != job.generation:
        return f"generation {result.generation}, the job's is {job.generation}"
    if result.length > job.timestep_limit:
        return f"length {result.length} > the timestep limit {job.timestep_limit}"
    try:
        if form is not None:
            form.check(result.bc, "bc")
        if job.phase != Phase.TRAIN and result.bc is not None:
            wire.unpack_bc(result.bc)  # it joins the archive: it must inflate to its shape
    except wire.WireError as exc:
        return str(exc)
    return None
