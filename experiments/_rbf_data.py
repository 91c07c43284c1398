"""The RBF-model study's data (`experiments.rbf_model`): one compiled batch of closed-loop
MVEM runs, the paper's training-data kind (RAS throttle plus a PRBS on the fuel), for the
train, validation, test, test + fault and extra test seeds."""

from __future__ import annotations

import numpy as np


def data_seeds(seed: int, n_extra: int) -> dict:
    """The study's data seeds at base seed `seed` (`fdi.seed_roles(seed, "rbf_model")`):
    `train`, `val`, `test` (one each) and `extra` (`n_extra` more test seeds)."""
    import fdi

    roles = fdi.seed_roles(seed, "rbf_model")
    return {"train": roles["model_training"][0], "val": roles["model_selection"][0],
            "test": roles["model_test"][0],
            "extra": list(roles["model_test"][1:1 + n_extra]), "key": roles["keys"][0]}


def make_data(cfg, seed: int) -> tuple[dict, list[str]]:
    """Simulate every data set of the study in one batch.

    **Arguments:**

    - `cfg`: the study's `Config` (samples, step, PRBS amplitude, noise, fault, extra seeds).
    - `seed`: the base seed; the data seeds are the `rbf_model` study's in the seed
      registry (`data_seeds`), shared with no other study.

    **Returns:** `(data, extra)`: `data` maps a data-set name ("train", "val", "test",
    "test_fault", "train_noisy" if `cfg.noisy_rows`, "test_extra:k") to its inputs and
    measured outputs `(u, y)`, arrays of shape (n_samples, 2) and (n_samples, 4); `extra`
    lists the extra test sets' names.

    Call after x64 is on (the caller's job): mvem_jax's module-level constants take the
    dtype in force when it is first imported.
    """
    import fdi
    import mvem_jax as mj

    P = mj.EngineParams()
    ctrl = mj.Controller(mj.calibrate_feedforward(P), mj.PAPER_GAINS)
    seeds = data_seeds(seed, cfg.extra_test_seeds)
    a, b = cfg.fault_window
    fault = mj.make_faults({"speed_sensor": (cfg.fault_magnitude, (a - 0.5) * cfg.dt,
                                             (b - 0.5) * cfg.dt)})
    healthy = mj.no_faults()
    plan = [("train", seeds["train"], healthy, 0.0), ("val", seeds["val"], healthy, 0.0),
            ("test", seeds["test"], healthy, 0.0), ("test_fault", seeds["test"], fault, 0.0)]
    if cfg.noisy_rows:  # the same throttle realisation as "train", with sensor noise
        plan.append(("train_noisy", seeds["train"], healthy, cfg.noise))
    plan += [(f"test_extra:{k}", s, healthy, 0.0) for k, s in enumerate(seeds["extra"])]
    batch = fdi.make_batch([p[1] for p in plan], [p[2] for p in plan], cfg.prbs_amplitude,
                           [p[3] for p in plan])
    trajs = fdi.run_scenarios(P, ctrl, batch, n_samples=cfg.n_samples, dt=cfg.dt)
    if not np.all(np.asarray(trajs.ok)):
        raise RuntimeError(f"closed-loop simulation failed: {np.asarray(trajs.ok).tolist()}")
    U, Y = np.asarray(fdi.inputs_of(trajs)), np.asarray(trajs.y_meas)
    data = {p[0]: (U[i], Y[i]) for i, p in enumerate(plan)}
    extra = [p[0] for p in plan if p[0].startswith("test_extra")]
    return data, extra
