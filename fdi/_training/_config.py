"""The configuration of detector training and the seeds of its data roles."""

from __future__ import annotations

import dataclasses
import time

import mvem_jax as mj

from .._checks import did_you_mean
from .._seeds import seed_roles

# Magnitude factors (on Table 3's) of the classifier's training runs: both signs, never the
# factors it is evaluated on (1/2, 1, 3/2, -1, 3). The leak only grows air (no negative leak).
TRAIN_FACTORS = (-2.5, -1.25, -0.75, -0.35, 0.35, 0.75, 1.25, 2.5)
# Evaluation sequences at magnitudes the classifier was not trained at (factor on Table 3's).
UNSEEN = {"half": 0.5, "paper": 1.0, "x1.5": 1.5, "flipped": -1.0, "large": 3.0}
UNSEEN_SHIFT = 75  # samples added to every Table 4 onset in the unseen sequences


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every choice of detector training (written into `metrics.json` and `train.json`).

    Lengths are in samples of `dt` seconds; `noise` is the relative std of the sensor noise.
    """

    n_samples: int = 2070  # per long data set (the paper's 2070)
    dt: float = 0.1  # s
    noise: float = 0.002  # relative sensor-noise std
    prbs_amplitude: float = 5e-5  # kg/s on the fuel of the modelling data (paper section 1)
    hidden: int = 15  # model RBF units (paper: 15)
    model_candidates: tuple[tuple[str, float], ...] = (
        ("paper_text", 5.0), ("paper_text", 3.0), ("paper_text", 8.0),
        ("i12_o12", 3.0))  # (lags, width factor); i12_o12 x5, x8 diverge in the free run
    linear: bool = True  # a linear tail y = Wφ + A·x + b (False = the paper's pure RBF)
    rls_mu: float = 1.0  # model RLS forgetting factor (the paper's 0.98 is reported too)
    model_training: str = "gradient_free_run"  # or "rls" (the RLS candidate alone)
    free_run_start: tuple[str, float] = ("i12_o12", 3.0)  # the RLS candidate LM starts from
    free_run_horizons: tuple[int | None, ...] = (None,)  # fdi.fit_free_run schedule: one
    free_run_iterations: tuple[int, ...] = (80,)  # free run over the record, 80 LM steps
    free_run_l1_scale: float | None = 1e-3  # Charbonnier ε: the loss ≈ the MAE Table 5 scores
    free_run_output_weights: tuple[float, ...] | None = None
    n_model_test: int = 3  # Table 5 test seeds (mean and worst reported)
    filter_mu: float = 0.9  # eq. 16 low-pass constant
    warmup: int = 50  # samples not scored at the start (filters and model settle)
    grace: int = 50  # fault-free samples after each fault not scored as false alarms
    n_consecutive: int = 3  # samples outside the band before an alarm
    band_rule: str = "conformal"  # or "quantile" (the quantile rule, always reported beside)
    target_far: float = 1e-3  # per-sample FAR the conformal bound is held to
    # fault-free calibration runs; with n >= (1 - t)/t = 999 no calibration score may exceed
    # the scale, so the bands are the calibration maximum
    n_calibration: int = 1000
    n_holdout: int = 400  # fresh fault-free runs of the calibration length that check it
    # length of the calibration and hold-out runs: the longest fault-free run (from its
    # first sample) the per-run false-alarm statement covers
    calibration_samples: int = 2070
    short_samples: int = 400  # length of the classifier runs
    quantile: float = 0.999  # band shape: quantile of fault-free filtered residuals...
    margin: float = 0.1  # ...plus this relative margin
    n_shape: int = 3  # fault-free long runs that set the band shape
    # fault-free runs of the calibration length whose per-channel run maxima widen each
    # channel's band before the common conformal scale (fdi.widen_to_run_maxima; 0: the
    # quantile shape alone, so the heaviest-tailed channel sets every channel's scale)
    n_width_runs: int = 100
    classifier_hidden: tuple[int, ...] = (50, 150, 250)  # candidates (the paper's; it chose 250)
    classifier_features: tuple[str, ...] = ("raw", "direction")  # multi-magnitude variants
    classifier_onset: int = 100  # sample at which each classifier run's fault starts
    classifier_no_fault_runs: int = 4
    isolation_threshold: float = 0.1  # paper
    extra_seeds: int = 20  # fresh realisations of the Table 4 sequence (robustness block)
    unseen_seeds: int = 3  # realisations per unseen-magnitude kind
    kmeans_restarts: int = 4
    compare_paper_settings: bool = True  # also fit μ = 0.98 and the 16-input reading
    controller: str = "paper"  # the ECU's PID (mvem_jax.controller_gains): "paper" | "tuned"
    out_of_range_seeds: int = 2  # realisations per out-of-range kind (fdi.OUT_OF_RANGE)
    unknown_share: float = 0.05  # share of alarmed faulty validation samples said "unknown"

    def __post_init__(self):
        if self.band_rule not in ("conformal", "quantile"):
            raise ValueError(f"band_rule must be 'conformal' or 'quantile', got "
                             f"{self.band_rule!r}")
        import mvem_jax as mj

        if self.controller not in mj.CONTROLLERS:
            raise ValueError(f"controller must be one of {', '.join(mj.CONTROLLERS)}, got "
                             f"{self.controller!r}")
        if not 0 <= self.out_of_range_seeds <= 10:
            raise ValueError(f"out_of_range_seeds must be in 0..10, got "
                             f"{self.out_of_range_seeds!r}")
        if not 0.0 < self.unknown_share < 0.5:
            raise ValueError(f"unknown_share must be in (0, 0.5), got {self.unknown_share!r}")
        if isinstance(self.n_width_runs, bool) or not isinstance(self.n_width_runs, int) \
                or not 0 <= self.n_width_runs <= 4096:
            raise ValueError(f"n_width_runs must be an integer in [0, 4096], got "
                             f"{self.n_width_runs!r}")
        if self.model_training not in ("gradient_free_run", "rls"):
            raise ValueError(f"model_training must be 'gradient_free_run' or 'rls', got "
                             f"{self.model_training!r}")
        if isinstance(self.n_model_test, bool) or not isinstance(self.n_model_test, int) \
                or not 1 <= self.n_model_test <= 100:
            raise ValueError(f"n_model_test must be an integer in [1, 100], got "
                             f"{self.n_model_test!r}")

    @property
    def spec(self) -> str:
        """The first model candidate's lags (for studies that fit one model)."""
        return self.model_candidates[0][0]

    @property
    def width_scale(self) -> float:
        """The first model candidate's width factor."""
        return self.model_candidates[0][1]

    @classmethod
    def from_dict(cls, record: dict) -> TrainConfig:
        """The configuration that `dataclasses.asdict` gave `record` (as `train.json` and
        `metrics.json` keep it, JSON's lists back to tuples); an unknown key is an error
        that names it."""
        fields = sorted(f.name for f in dataclasses.fields(cls))
        for key in record:
            if key not in fields:
                raise ValueError(f"record: unknown TrainConfig field {key!r}"
                                 f"{did_you_mean(key, fields)} (allowed: {', '.join(fields)})")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, list) else v

        return cls(**{k: tup(v) for k, v in record.items()})

    @classmethod
    def quick(cls) -> TrainConfig:
        """A smaller configuration for smoke runs (one model candidate, fewer classifiers
        and realisations)."""
        return cls(classifier_hidden=(50,), extra_seeds=4, unseen_seeds=1, kmeans_restarts=2,
                   out_of_range_seeds=1,
                   model_candidates=(("paper_text", 5.0),), n_holdout=200,
                   classifier_features=("direction",), compare_paper_settings=False)


TRAIN_STAGES = ("calibrate feed-forward table", "simulate closed-loop data (batched kernel)",
                "train independent RBF model (RLS, then LM through the free run)",
                "residuals of every run",
                "bands from fault-free data (conformal)", "train fault classifiers")


class StageLog:
    """A progress display: one line per stage with its wall time (`times` keeps them)."""

    def __init__(self, names, verbose=True):
        self.names, self.verbose, self.times, self._t = list(names), verbose, {}, None
        self._i = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def start(self, name):
        self._i += 1
        self._name, self._t = name, time.perf_counter()
        if self.verbose:
            print(f"[{self._i}/{len(self.names)}] {name} ...", end="", flush=True)

    def done(self, note=""):
        dt = time.perf_counter() - self._t
        self.times[self._name] = dt
        if self.verbose:
            print(f" {dt:5.1f} s{('  ' + note) if note else ''}", flush=True)


def data_roles(cfg: TrainConfig, seed: int, n_test: int) -> dict:
    """Which seeds each data role draws (as written into `metrics.json`): the `reproduce`
    study's ranges of the seed registry (`fdi.seed_roles(seed)`)."""
    sr = seed_roles(seed)

    def seeds(role, n):
        r = sr[role]
        return f"seed {r[0]}" if n == 1 else f"seeds {r[0]}..{r[n - 1]}"

    n_cls = cfg.classifier_no_fault_runs + sum(
        1 for n in mj.FAULT_NAMES for f in (*TRAIN_FACTORS, 1.0)
        if not (n == "air_leak" and f < 0))
    return {
        "model training": seeds("model_training", 1) + " (noise-free outputs)",
        "model selection (lags, width factor, LM stopping point)": seeds("model_selection", 1),
        "Table 5 MAE (test)": seeds("model_test", cfg.n_model_test),
        "band shape (quantile rule)": seeds("band_shape", cfg.n_shape),
        "band widths (per-channel run maxima)": (
            f"seeds {sr['band_shape'][cfg.n_shape]}.."
            f"{sr['band_shape'][cfg.n_shape + cfg.n_width_runs - 1]}"
            if cfg.n_width_runs else "none (quantile shape alone)"),
        "band scale (conformal calibration)": seeds("band_calibration", cfg.n_calibration),
        "bound check (hold-out)": seeds("holdout", cfg.n_holdout),
        "calibration and hold-out run length": f"{cfg.calibration_samples} samples",
        "classifier training": seeds("classifier_training", n_cls),
        "classifier choice (variant, hidden units)": seeds("classifier_validation", n_cls),
        "Table 4 sequences (headline, robustness)": seeds("table4", max(n_test, 1)),
        "fault-free FAR": seeds("fault_free", max(n_test, 1)),
        "unseen magnitudes and onsets": f"seeds from {sr['unseen'][0]}",
        "fit keys (K-means, classifier)": seeds("keys", 2),
        "out-of-range magnitudes and fault shapes": f"seeds from {sr['extra'][0]}",
        "unknown-rule threshold": "the classifier-choice (validation) runs",
        "registry": f"fdi.seed_roles({int(seed)}): every role of every study and base seed "
                    "has its own range, shared with no other",
        "note": "no choice was made on the Table 5 test, Table 4, fault-free, hold-out or "
                "unseen or out-of-range seeds",
    }

# The paper's Table 5: free-run MAE of its 15-unit independent model, outputs scaled to [0, 1]
PAPER_TABLE5 = {"speed": 0.0038, "pressure": 0.0942, "temperature": 0.0027, "afr": 0.029}
