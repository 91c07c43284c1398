"""Bad input to `mvem-fdi sweep`: named errors (with a did-you-mean) from the config, the
one step that resolves it against the detector, the memory estimate and the command line."""

import argparse

import pytest
from _harness import CONFIG, ROOT, config_text, write

import fdi
from fdi.commands import sweep

# a saved detector to name in the configs: these checks read its meta, not its arrays
SAVED_DETECTOR = ROOT / "tests" / "data" / "detector_quick"


@pytest.mark.parametrize("edit, error, match", [
    (("samples = 300", "sampels = 300"), sweep.UnknownKeyError, "did you mean 'samples'"),
    (("kind = \"prbs\"", "kind = \"prbs\"\nhold_mni_samples = 3"), sweep.UnknownKeyError,
     "hold_min_samples"),
    (("duration_s = 5.0\n\n[[fault]]\nname = \"injector\"",
      "duration_s = 5.0\nonset_s = 1.0\n\n[[fault]]\nname = \"injector\""),
     sweep.UnknownKeyError, "onsets_s"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = [0.0, 1.2]"), sweep.MagnitudeRangeError,
     "air_leak"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = [-0.1]"), sweep.MagnitudeRangeError, "leak"),
    (("magnitudes = [-0.99]", "magnitudes = [-1.0]"), sweep.MagnitudeRangeError, "injector"),
    (("magnitudes = [0.0, 0.5]", "magnitudes = []"), sweep.EmptyGridError, "magnitudes"),
    (("seeds = 2", "seeds = 0"), sweep.EmptyGridError, "seeds"),
    (("onsets_s = [10.0]", "onsets_s = [1.0]"), sweep.SweepConfigError, "warm-up"),
    (("name = \"air_leak\"", "name = \"air_leek\""), sweep.SweepConfigError,
     "did you mean 'air_leak'"),
    (("noise = \"default\"", "noise = \"loud\""), sweep.SweepConfigError, "noise"),
    (("kind = \"prbs\"", "kind = \"stair\""), sweep.SweepConfigError, "staircase"),
    (("chunk = 4", "chunk = 4\ndtype = \"float16\""), sweep.SweepConfigError, "dtype"),
    (("chunk = 4", "chunk = 4\ncontroller = \"tunned\""), sweep.SweepConfigError,
     "did you mean 'tuned'"),
])
def test_bad_config_named_errors(tmp_path, edit, error, match):
    """Each mistake raises its error from reading the config or, for what depends on the
    detector's warm-up (the onsets), from `resolve` against the detector's meta."""
    text = config_text(SAVED_DETECTOR)
    assert edit[0] in text
    meta = fdi.read_detector_meta(SAVED_DETECTOR)["meta"]
    with pytest.raises(error, match=match):
        sweep.resolve(sweep.load_config(write(tmp_path, text.replace(edit[0], edit[1], 1))),
                      meta)


def test_resolve_settles_the_warmup_from_the_detector(tmp_path):
    """Without `warmup_samples`, the warm-up is the one the detector was trained with (its
    meta's `config.warmup`), else 50; the grace likewise; an onset inside it is refused."""
    text = config_text(SAVED_DETECTOR).replace("warmup_samples = 30\n", "").replace(
        "grace_samples = 20\n", "")
    cfg = sweep.load_config(write(tmp_path, text))
    assert (cfg.warmup, cfg.grace) == (None, None)
    spec = sweep.resolve(cfg, {"config": {"warmup": 80, "grace": 7}})
    assert (spec.warmup, spec.grace, spec.n_samples, spec.seed) == (80, 7, 300, 7)
    assert (sweep.resolve(cfg, {}).warmup, sweep.resolve(cfg, {}).grace) == (50, 50)
    with pytest.raises(sweep.SweepConfigError, match=r"onset 10.0 s \(sample 100\) must lie "
                                                     r"in the scored run, samples 101\.\.299"):
        sweep.resolve(cfg, {"config": {"warmup": 101}})


def test_empty_grid_missing_model_and_memory(tmp_path):
    text = config_text(SAVED_DETECTOR)
    head = text[:text.index("[[fault]]")]
    with pytest.raises(sweep.EmptyGridError):
        sweep.load_config(write(tmp_path, head))
    missing = CONFIG.format(detector=f'model = "{tmp_path / "nowhere"}"')
    with pytest.raises(sweep.ModelNotFoundError, match="nowhere") as e:
        sweep.load_config(write(tmp_path, missing))
    assert isinstance(e.value, FileNotFoundError) and isinstance(e.value, ValueError)
    with pytest.raises(sweep.SweepConfigError, match="no such file"):
        sweep.load_config(tmp_path / "absent.toml")
    with pytest.raises(sweep.SweepConfigError, match="valid TOML"):
        sweep.load_config(write(tmp_path, "samples = = 3"))
    # a chunk that cannot fit: estimated from samples x state x dtype against the RAM
    with pytest.raises(sweep.ChunkTooLargeError, match="chunk <="):
        sweep.check_memory(10**6, 2070, available=8 * 2**30)
    sweep.check_memory(1024, 2070, available=64 * 2**30)


def test_cli_parser(tmp_path):
    ap = argparse.ArgumentParser(prog="mvem-fdi")
    sub = ap.add_subparsers(dest="command", required=True)
    sweep.add_parser(sub)
    args = ap.parse_args(["sweep", "--config", "c.toml", "--out", "o", "--coordinator",
                          "127.0.0.1:1234", "--num-processes", "2", "--process-id", "1"])
    assert (args.config, args.out, args.coordinator, args.num_processes, args.process_id) == \
        ("c.toml", "o", "127.0.0.1:1234", 2, 1)
    assert args.func is sweep.cmd_sweep
    bad = write(tmp_path, config_text(SAVED_DETECTOR).replace("chunk = 4", "chunkk = 4"))
    args = ap.parse_args(["sweep", "--config", str(bad), "--out", str(tmp_path / "o")])
    with pytest.raises(sweep.UnknownKeyError, match="did you mean 'chunk'"):
        args.func(args)
    with pytest.raises(sweep.SweepConfigError, match="--coordinator"):
        sweep.main(bad, tmp_path / "o", num_processes=2, process_id=1)
