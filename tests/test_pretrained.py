"""Pretrained frozen perception (s2d_jax/rl/pretrained.py): names, records, the up-front
check, the stages that load instead of training, and the files the quick preset ships."""

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from s2d_jax.configs import TaskConfig, apply_overrides, preset
from s2d_jax.rl import clip, detect, pretrained


def test_a_bare_name_is_a_shipped_asset_and_a_path_is_a_path(tmp_path):
    assert pretrained.model_file("quick", "detect") == os.path.join(
        pretrained.ASSETS, "quick_detect.msgpack")
    p = str(tmp_path / "x_clip.msgpack")
    assert pretrained.model_file(p, "clip") == p
    assert pretrained.info_file(p) == str(tmp_path / "x.json")
    assert pretrained.info_file(str(tmp_path / "y_detect.msgpack")) == str(tmp_path / "y.json")
    with pytest.raises(ValueError, match="unknown kind 'policy'"):
        pretrained.model_file("quick", "policy")


def _record(tmp_path, config, name="p"):
    """A record for files ``name``_clip/_detect.msgpack in tmp_path (the files themselves
    written by the caller where a test loads them)."""
    path = str(tmp_path / f"{name}_detect.msgpack")
    pretrained.write_info(path, {"trained_for": pretrained.trained_for(config)})
    return path


def test_check_stops_on_a_missing_file_or_other_views_naming_both(tmp_path):
    base = preset("smoke")
    path = _record(tmp_path, base)
    cfg = apply_overrides(base, {"detect.pretrained": path})
    with pytest.raises(ValueError, match=r"file .*p_detect\.msgpack' does not exist"):
        pretrained.check(cfg)
    open(path, "wb").close()
    assert set(pretrained.check(cfg)) == {"detect"}  # present and made for these views
    other = apply_overrides(cfg, {"env.camera.width": "32"})
    with pytest.raises(ValueError, match=r"p_detect\.msgpack' was trained for "
                                         r"env\.camera\.width=16, this run has 32; set "
                                         r"detect\.pretrained= \(empty\)"):
        pretrained.check(other)
    other = apply_overrides(cfg, {"env.scene.num_landmarks": "7"})
    with pytest.raises(ValueError, match=r"env\.scene\.num_landmarks=.*this run has 7"):
        pretrained.check(other)
    # Oracle perception runs no detector: its file is not needed.
    assert pretrained.check(apply_overrides(other, {"perception": "oracle"})) == {}
    os.remove(pretrained.info_file(path))
    with pytest.raises(ValueError, match=r"its record .*p\.json' does not exist"):
        pretrained.check(cfg)


def test_a_field_added_since_the_files_were_trained_reads_as_its_default(tmp_path):
    """Files trained before env.task.stated_heading existed (their record lacks the key)
    were trained under its default, False: they fit a run at False and not one at True."""
    base = preset("smoke")
    assert TaskConfig().stated_heading is False and base.env.task.stated_heading is False
    path = str(tmp_path / "old_detect.msgpack")
    old = pretrained.trained_for(base)
    del old["env.task.stated_heading"]
    pretrained.write_info(path, {"trained_for": old})
    open(path, "wb").close()
    cfg = apply_overrides(base, {"detect.pretrained": path})
    assert set(pretrained.check(cfg)) == {"detect"}
    with pytest.raises(ValueError, match=r"old_detect\.msgpack' was trained for "
                                         r"env\.task\.stated_heading=False, this run has True"):
        pretrained.check(apply_overrides(cfg, {"env.task.stated_heading": "true"}))


def test_the_main_job_refuses_a_missing_pretrained_file_before_any_work(tmp_path, capsys):
    from experiments import grpo_openfly

    run_dir = tmp_path / "run"
    argv = ["--preset", "smoke", "--run-dir", str(run_dir),
            "--set", f"clip.pretrained={tmp_path / 'none_clip.msgpack'}"]
    assert grpo_openfly.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: pretrained perception file") and "none_clip" in err
    assert not run_dir.exists()


def _with_pretrained_files(tmp_path, config, encoder, detector):
    """``config`` loading ``encoder`` and ``detector`` from files written under ``tmp_path``
    (the detector's beside its record, made for ``config``'s views)."""
    clip.save_clip(str(tmp_path / "p_clip.msgpack"), encoder)
    det_path = _record(tmp_path, config)
    detect.save_detector(det_path, detector)
    return apply_overrides(config, {"clip.pretrained": str(tmp_path / "p_clip.msgpack"),
                                    "detect.pretrained": det_path})


def test_stages_load_pretrained_perception_instead_of_training(tmp_path, smoke_config,
                                                              smoke_trainer, smoke_detector):
    """clip and detect with ``pretrained`` set: the stages' checkpoints hold the files'
    parameters (nothing trained), and the detect stage still measures its detector."""
    from s2d_jax.experiment import run

    like = clip.init_for(jax.random.PRNGKey(0), smoke_config.env, smoke_config.clip)
    enc = like.replace(image=jax.tree.map(lambda x: x + 0.25, like.image))  # not the init
    cfg = _with_pretrained_files(tmp_path, smoke_config, enc, smoke_detector)
    run_dir = tmp_path / "run"
    run(cfg, str(run_dir), stages=("clip", "detect"), progress=False, precompile=False,
        overlap=False, trainer=smoke_trainer)
    with open(run_dir / "metrics.jsonl") as f:
        lines = [json.loads(line) for line in f]
    by_stage = {r["stage"]: r for r in lines if r["stage"] in ("clip", "detect")}
    assert by_stage["clip"]["step"] == 0 and by_stage["clip"]["clip/pretrained"] == 1.0
    assert "clip/loss" not in by_stage["clip"]  # no training step ran
    d = by_stage["detect"]
    assert d["detect/pretrained"] == 1.0 and "detect/loss" not in d and 0 <= d["detect/ap50"]
    from s2d_jax.configs import to_dict
    from s2d_jax.rl.checkpoint import stage_checkpointer

    saved = json.loads(json.dumps(to_dict(cfg), default=float))
    got_det = stage_checkpointer(str(run_dir), "detect", saved).restore(smoke_detector)[0]
    got_enc = stage_checkpointer(str(run_dir), "clip", saved).restore(like)[0]
    for a, b in ((got_det.det, smoke_detector.det), (got_enc.image, enc.image),
                 (got_enc.text, like.text)):
        jax.tree.map(np.testing.assert_array_equal, a, b)


@pytest.mark.parametrize("name", ["quick", "full"])
def test_a_presets_shipped_perception_fits_it_and_still_detects(name):
    """The files the quick and full presets load exist, were made for their views and sizes,
    and on held-out views still detect about as well as their record says: a renderer or
    scene generator changed since they were trained fails here, not in a user's run."""
    from s2d_jax.rl import detect_eval

    cfg = preset(name)
    assert cfg.clip.pretrained == cfg.detect.pretrained == name
    records = pretrained.check(cfg)
    clip.load_clip(pretrained.model_file(name, "clip"),
                   clip.init_for(jax.random.PRNGKey(0), cfg.env, cfg.clip))
    det = detect.load_detector(pretrained.model_file(name, "detect"),
                               detect.init_params(jax.random.PRNGKey(0), cfg.env, cfg.detect))
    recorded = records["detect"]["metrics"]["val_unseen/det/ap50"]
    q = detect_eval.evaluate_detector(det, jax.random.PRNGKey(3), cfg.env, cfg.detect,
                                      episodes=16, views=4)
    # 16 x 4 views hold about 100 landmarks: AP is measured to about +-0.1 here.
    assert q["det/ap50"] > recorded - 0.15, (q, recorded)
    assert q["det/ap50"] > 0.3 and q["ground/recall"] > 0.3, q


def test_trained_for_lists_the_view_and_instruction_generators():
    cfg = preset("quick")
    t = pretrained.trained_for(cfg)
    for f in dataclasses.fields(cfg.env.camera):
        assert f"env.camera.{f.name}" in t
    assert t["env.task.stated_climb"] == cfg.env.task.stated_climb
    assert t["env.perception.min_pixels"] == cfg.env.perception.min_pixels
    json.dumps(t)  # a record is JSON


def test_a_sweep_shares_pretrained_perception_and_says_so(tmp_path, smoke_config,
                                                         smoke_detector):
    """A sweep's shared encoders come from the files as the main job's stages do: kept in
    its ``clip/`` and ``detect/``, the detector measured, the report naming the source."""
    from s2d_jax.sweep.runner import Runner, perception_record
    from s2d_jax.sweep.variants import SWEEPS

    like = clip.init_for(jax.random.PRNGKey(0), smoke_config.env, smoke_config.clip)
    enc = like.replace(text=jax.tree.map(lambda x: x - 0.5, like.text))
    cfg = _with_pretrained_files(tmp_path, smoke_config, enc, smoke_detector)
    run_dir = tmp_path / "sweep"
    run_dir.mkdir()
    runner = Runner(SWEEPS["ladder"], cfg, str(run_dir), [0], resume=False, progress=False)
    jax.tree.map(np.testing.assert_array_equal, runner.clip_params().text, enc.text)
    jax.tree.map(np.testing.assert_array_equal, runner.detector().det, smoke_detector.det)
    assert (run_dir / "clip").is_dir() and (run_dir / "detect").is_dir()
    rec = perception_record(cfg, str(run_dir))
    assert rec["trained_by"] == f"pretrained ({cfg.detect.pretrained})" and rec["steps"] is None
    assert 0.0 <= rec["ap50"] <= 1.0 and "ground_recall" in rec
