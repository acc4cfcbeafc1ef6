"""U-Net math against hand-computed values (BCE, Dice incl. empty edges, loss variants, Sobel edge targets),
the network's input handling, the model folder round trip and a short training run that lowers the loss."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gaphl.perception import unet
from gaphl.sim.grid import HEIGHTMAP_SHAPE

TINY = unet.UNetConfig(features=(8, 16))


@pytest.fixture(scope="session")
def tiny_params():
    return unet.init_params(TINY, jax.random.PRNGKey(0))


# ---------------------------------------------------------------------------------------------- losses
def test_bce_with_logits_hand_computed():
    logits = jnp.array([0.0, 2.0, -3.0, 40.0])
    targets = jnp.array([1.0, 0.0, 0.0, 1.0])
    # -log sigmoid(0) = log 2; -log(1 - sigmoid(2)) = 2 + log(1 + e^-2); -log(1 - sigmoid(-3)) = log(1 +
    # e^-3); -log sigmoid(40) = log(1 + e^-40) ~ 0 (no overflow)
    expected = (math.log(2) + 2
                + math.log1p(math.exp(-2)) + math.log1p(math.exp(-3)) + math.log1p(math.exp(-40))) / 4
    assert float(unet.bce_with_logits(logits, targets)) == pytest.approx(expected, rel=1e-6)
    assert float(unet.bce_probabilities(jax.nn.sigmoid(logits), targets)) == pytest.approx(expected, rel=1e-4)


def test_dice_hand_computed_and_empty_edges_without_nan():
    t = jnp.array([[1.0, 0.0, 0.0, 0.0]])
    # p = (0.5, 0.5, 0, 0): inter 0.5, sum p 1, sum t 1 -> 1 - (2 * 0.5 + 1) / (1 + 1 + 1) = 1/3
    p = jnp.array([[0.5, 0.5, 0.0, 0.0]])
    assert float(unet.dice_loss_probabilities(p, t)) == pytest.approx(1 / 3, rel=1e-6)
    # logits 0 -> p = 0.5 everywhere: inter 0.5, sum p 2, sum t 1 -> 1 - 2 / 4 = 0.5
    assert float(unet.dice_loss(jnp.zeros((1, 4)), t)) == pytest.approx(0.5, rel=1e-6)
    # empty target, empty prediction: 1 - 1 / (sum p + 1) ~ 0 ; with p = 0.5 everywhere: 1 - 1 / 3
    empty = jnp.zeros((1, 4))
    assert float(unet.dice_loss(jnp.full((1, 4), -30.0), empty)) == pytest.approx(0.0, abs=1e-6)
    assert float(unet.dice_loss(jnp.zeros((1, 4)), empty)) == pytest.approx(2 / 3, rel=1e-6)
    # exactly zero probabilities and targets: finite value and finite gradient
    value, grad = jax.value_and_grad(lambda p: unet.dice_loss_probabilities(p, empty))(jnp.zeros((1, 4)))
    assert float(value) == 0.0 and np.all(np.isfinite(np.asarray(grad)))
    # pooled over the batch: frame 2 adds 0.5 to sum p only -> 1 - (2 * 0.5 + 1) / (1.5 + 1 + 1) = 1 - 2 / 3.5
    both = unet.dice_loss_probabilities(jnp.concatenate([p, jnp.array([[0.0, 0.0, 0.0, 0.5]])]),
                                        jnp.concatenate([t, empty]))
    assert float(both) == pytest.approx(1 - 2 / 3.5, rel=1e-6)
    assert float(unet.dice_from_sums(jnp.array(0.5), jnp.array(1.5),
                                     jnp.array(1.0))) == pytest.approx(1 - 2 / 3.5)


def test_unet_loss_variants_combine_terms():
    gt = jnp.zeros((1, *HEIGHTMAP_SHAPE))
    pred = gt + 0.02  # L1 = 0.02 m / 0.1 m = 0.2 normalized
    target = jnp.zeros_like(gt).at[0, 3, :].set(1.0)
    logits = jnp.zeros_like(gt)  # BCE = log 2; Dice = 1 - (2*0.5*17 + 1) / (0.5*425 + 17 + 1)
    bce, dice = math.log(2), 1 - (17 + 1) / (212.5 + 18)
    expected = {"ours": 0.2 + 0.5 * (bce + dice), "only_dice": 0.2 + 0.5 * dice, "only_bce": 0.2 + 0.5 * bce,
                "no_edge": 0.2}
    for variant, value in expected.items():
        total, aux = unet.unet_loss(pred, logits, gt, target, lambda_edge=0.5, variant=variant,
                                    height_scale_m=0.1)
        assert float(total) == pytest.approx(value, rel=1e-5), variant
        assert float(aux["l1"]) == pytest.approx(0.2,
                                                 rel=1e-5) and float(aux["bce"]) == pytest.approx(bce,
                                                                                                  rel=1e-5)
    with pytest.raises(ValueError, match="variant"):
        unet.unet_loss(pred, logits, gt, target, lambda_edge=0.5, variant="both", height_scale_m=0.1)


def test_height_edge_weight_is_a_weighted_l1():
    gt = jnp.zeros((1, *HEIGHTMAP_SHAPE))
    target = jnp.zeros_like(gt).at[0, 3, :].set(1.0)          # 17 edge cells of 425
    pred = gt.at[0, 3, :].set(0.1)                            # 10 cm error on the edge cells only
    # plain: 17 * 1.0 / 425 = 0.04 (normalized units); weight 2 on edges: 3 * 17 * 1.0 /
    # (408 + 3 * 17) = 51 / 459
    _, plain = unet.unet_loss(pred, gt, gt, target, lambda_edge=0.0, variant="no_edge", height_scale_m=0.1)
    _, weighted = unet.unet_loss(pred, gt, gt, target, lambda_edge=0.0, variant="no_edge", height_scale_m=0.1,
                                 height_edge_weight=2.0)
    assert float(plain["l1"]) == pytest.approx(17 / 425, rel=1e-5)
    assert float(weighted["l1"]) == pytest.approx(51 / 459, rel=1e-5)


# ---------------------------------------------------------------------------------------------- edges
def _staircase() -> np.ndarray:
    """Steps of 10 cm between ix 11|12 and 17|18, a 3 cm bump (below threshold) between
    iy 3|4, base at -0.9."""
    h = np.full(HEIGHTMAP_SHAPE, -0.9, np.float32)
    h[12:] += 0.10
    h[18:] += 0.10
    h[:6, :4] += 0.03  # only where no riser is nearby
    return h


def test_edge_detector_marks_both_sides_of_each_stair_riser():
    h = _staircase()
    jump = unet.sobel_jump_numpy(h)
    assert np.allclose(jump[[11, 12, 17, 18], 8], 0.10, atol=1e-6)  # |Sobel| / 4 = the step height
    expected = np.zeros(HEIGHTMAP_SHAPE, np.float32)
    expected[[11, 12, 17, 18], :] = 1.0
    np.testing.assert_array_equal(unet.edge_targets(h), expected)
    assert unet.edge_targets(np.full(HEIGHTMAP_SHAPE, -0.9)).sum() == 0  # flat: no edge, no border artifacts
    with pytest.raises(ValueError, match="NaN"):
        unet.edge_targets(np.full(HEIGHTMAP_SHAPE, np.nan))


def test_jax_sobel_matches_opencv_and_soft_edges_follow_targets():
    rng = np.random.default_rng(1)
    frames = unet.synthetic_frames(rng, 6)["gt_height"]
    np.testing.assert_allclose(np.asarray(unet.sobel_jump(jnp.asarray(frames))),
                               unet.sobel_jump_numpy(frames),
                               atol=1e-5)
    h = _staircase()[None]
    soft = np.asarray(unet.soft_edge_probability(jnp.asarray(h), unet.UNetConfig()))
    target = unet.edge_targets(h)
    flat = unet.sobel_jump_numpy(h) < 0.01
    # sigmoid((0.1 - 0.04) / 0.005) on risers, sigmoid(-8) on flat cells, < 0.5 on the 3 cm bump
    assert soft[target > 0].min() > 0.999 and soft[flat].max() < 1e-3 and soft[target == 0].max() < 0.5


# ---------------------------------------------------------------------------------------------- network
def test_apply_shapes_ignores_hole_values_and_normalizes(tiny_params):
    apply_fn = unet.make_apply_fn(TINY)
    rng = np.random.default_rng(0)
    d = unet.synthetic_frames(rng, 3)
    mask = jnp.asarray(d["mask"])
    raw_nan = jnp.asarray(d["raw_height"])  # NaN in holes
    raw_zero = jnp.where(mask > 0, raw_nan, 0.0)
    raw_junk = jnp.where(mask > 0, raw_nan, 123.0)
    h0, e0 = apply_fn(tiny_params, raw_nan, mask)
    assert h0.shape == (3, *HEIGHTMAP_SHAPE) and e0.shape == (3, *HEIGHTMAP_SHAPE)
    assert np.all(np.isfinite(np.asarray(h0)))
    for raw in (raw_zero, raw_junk):
        np.testing.assert_allclose(np.asarray(apply_fn(tiny_params, raw, mask)[0]), np.asarray(h0), atol=1e-6)
    # centre = mean of valid cells: rows 0-11 at -0.7, rows 12-17 at -0.5 valid -> (12 * -0.7 + 6 * -0.5) /
    # 18; no valid cell -> default_centre_m; input = (raw - centre) / 0.1 on valid cells, 0 in holes
    raw = jnp.full((2, *HEIGHTMAP_SHAPE), -0.5).at[:, :12].set(-0.7)
    m = jnp.ones((2, *HEIGHTMAP_SHAPE)).at[0, 18:].set(0.0).at[1].set(0.0)
    x, centre = unet.normalize_input(raw, m, TINY)
    c0 = (12 * -0.7 + 6 * -0.5) / 18
    assert float(centre[0, 0, 0]) == pytest.approx(c0,
                                                   abs=1e-5) and float(centre[1, 0, 0]) == pytest.approx(-0.9)
    assert float(x[0, 0, 0, 0]) == pytest.approx((-0.7 - c0) / 0.1, abs=1e-4) and float(x[0, 20, 0, 0]) == 0.0
    assert float(jnp.abs(x[1]).sum()) == 0.0 and float(x[0, 20, 0, 1]) == 0.0 and float(x[0, 0, 0, 1]) == 1.0
    assert unet.UNetConfig().padded_shape == (28,
                                              20) and unet.UNetConfig(features=(8, 16, 32,
                                                                                64)).padded_shape == (32, 24)


def test_level_channel_carries_the_frame_level_and_old_folders_load(tmp_path):
    # raw map: every cell at -0.85 m, default_centre_m -0.9, scale 0.1 -> level (-0.85 + 0.9) / 0.1 = 0.5
    # everywhere (holes too); a frame with no valid cell has centre = default -> level 0
    config = unet.UNetConfig(features=(8, 16), level_channel=True)
    raw = jnp.full((2, *HEIGHTMAP_SHAPE), -0.85)
    m = jnp.ones((2, *HEIGHTMAP_SHAPE)).at[0, :3].set(0.0).at[1].set(0.0)
    x, _ = unet.normalize_input(raw, m, config)
    assert x.shape == (2, *HEIGHTMAP_SHAPE, 3) and config.input_channels == 3
    np.testing.assert_allclose(np.asarray(x[0, ..., 2]), 0.5, atol=1e-4)
    np.testing.assert_allclose(np.asarray(x[1, ..., 2]), 0.0, atol=1e-6)
    assert unet.normalize_input(raw, m, TINY)[0].shape[-1] == 2
    # the level moves the output: the same centred map at two levels gives two maps (not only a shift)
    params = unet.init_params(config, jax.random.PRNGKey(1))
    apply_fn = unet.make_apply_fn(config)
    ones = jnp.ones((1, *HEIGHTMAP_SHAPE))
    lo, hi = (apply_fn(params, jnp.full((1, *HEIGHTMAP_SHAPE), z), ones)[0] for z in (-0.9, -0.6))
    assert float(jnp.std((hi - 0.3) - lo)) > 1e-4
    folder = unet.save_unet(tmp_path / "level", params, config)
    assert unet.load_unet(folder)[2].level_channel
    # a folder written before the setting existed (no key in its config) loads as level_channel False
    old = unet.save_unet(tmp_path / "old", unet.init_params(TINY, jax.random.PRNGKey(0)), TINY)
    meta = json.loads((old / unet.CONFIG_FILE).read_text())
    del meta["config"]["level_channel"]
    (old / unet.CONFIG_FILE).write_text(json.dumps(meta))
    assert not unet.load_unet(old)[2].level_channel


def test_no_edge_variant_has_no_edge_head():
    config = unet.UNetConfig(features=(8, 16), variant="no_edge")
    params = unet.init_params(config, jax.random.PRNGKey(0))
    assert "edge_head" not in params and "height_head" in params
    with pytest.raises(ValueError, match="variant"):
        unet.UNetConfig(variant="dice")


def test_save_load_round_trip_and_clear_errors(tmp_path, tiny_params):
    apply_fn = unet.make_apply_fn(TINY)
    raw = jnp.full((1, *HEIGHTMAP_SHAPE), -0.85)
    mask = jnp.ones((1, *HEIGHTMAP_SHAPE))
    folder = unet.save_unet(tmp_path / "ours", tiny_params, TINY, extra={"seed": 0})
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # temp folder renamed away
    apply2, params2, config2 = unet.load_unet(folder)
    assert config2 == TINY
    np.testing.assert_array_equal(np.asarray(apply2(params2, raw, mask)[0]),
                                  np.asarray(apply_fn(tiny_params, raw, mask)[0]))
    other = unet.save_unet(tmp_path / "wider", unet.init_params(unet.UNetConfig(features=(8, 32)),
                                                                jax.random.PRNGKey(0)), TINY)
    with pytest.raises(ValueError, match="does not match the network"):  # weights of another config
        unet.load_unet(other)
    (folder / unet.PARAMS_FILE).write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match="params.msgpack"):
        unet.load_unet(folder)
    (folder / unet.PARAMS_FILE).unlink()
    with pytest.raises(FileNotFoundError, match="03_train_unet"):
        unet.load_unet(folder)


def test_a_few_training_steps_lower_the_loss():
    rng = np.random.default_rng(0)
    d = unet.synthetic_frames(rng, 32)
    batch = {"raw_height": jnp.asarray(np.nan_to_num(d["raw_height"])), "mask": jnp.asarray(d["mask"]),
             "gt_height": jnp.asarray(d["gt_height"]),
             "edge_target": jnp.asarray(unet.edge_targets(d["gt_height"]))}
    optimizer = optax.adam(3e-3)
    params = unet.init_params(TINY, jax.random.PRNGKey(1))
    opt_state = optimizer.init(params)
    step = unet.make_train_step(TINY, optimizer)
    losses = []
    for _ in range(40):
        params, opt_state, loss, _ = step(params, opt_state, batch)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.6 * losses[0], losses


def test_reconstruction_figure_titles_say_what_the_picked_frames_show():
    from gaphl.perception import unet_report

    names = ("flat", "stairs_up", "gaps")
    gt = np.full((5, 25, 17), -0.83, np.float32)
    gt[1, 12:] += 0.15           # stairs: a 15 cm riser along x (forward)
    gt[2, 10:14] -= 0.5          # a gap across the path
    gt[3, :, 9:] += 0.15         # stairs seen side-on: the riser runs along y
    gt[4, 12:] += 0.01           # stairs type, but only a 1 cm step: not "showing" stairs
    d = {"gt_height": gt, "terrain_type": np.array([0, 1, 2, 1, 1])}
    assert unet_report.pick_reconstruction_examples(d, names) == [
        ("frontal stairs (stairs_up)", 1), ("gap (gaps)", 2), ("side-facing stairs (stairs_up)", 3)]
    only_flat = {"gt_height": gt[[0, 4]], "terrain_type": np.array([0, 1])}
    picks = unet_report.pick_reconstruction_examples(only_flat, names)
    assert [label for label, _ in picks] == ["no frontal stairs in the test split; stairs_up (flat here)",
                                             "no gap in the test split; flat",
                                             "no side-facing stairs in the test split; stairs_up (flat here)"]
    assert [i for _, i in picks] == [1, 0, 1]  # two frames only: the third row repeats the most relief
