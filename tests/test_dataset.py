"""MCAP depth dataset: exact round trip, Foxglove-readable channels, format 1 files still read, clear errors
on damaged files, checksums, episode splits."""

import base64
import json
import os

import numpy as np
import pytest

from gaphl.core import fileio
from gaphl.perception import dataset
from gaphl.sim import grid

DEPTH_SHAPE = (4, 6)


def _frames(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    f32 = lambda *s: rng.normal(size=s).astype(np.float32)
    return {
        "depth_m": np.abs(f32(n, *DEPTH_SHAPE)) * np.float32(1 / 3),  # values with long float32 mantissas
        "height_raw": f32(n, *grid.HEIGHTMAP_SHAPE),
        "height_mask": rng.uniform(size=(n, *grid.HEIGHTMAP_SHAPE)) < 0.7,
        "height_gt": f32(n, *grid.HEIGHTMAP_SHAPE),
        "base_pos_m": f32(n, 3),
        "base_quat_wxyz": f32(n, 4),
        "command": f32(n, 3),
        "episode_id": np.arange(n, dtype=np.int64) // 3,
        "env_id": np.arange(n, dtype=np.int64) % 2,
        "terrain_type": np.arange(n, dtype=np.int64) % 6,
        "terrain_level": np.arange(n, dtype=np.int64) % 10,
        "sim_time_ns": np.arange(n, dtype=np.int64) * 100_000_000 + 1_234_567_891,
    }


@pytest.fixture()
def written(tmp_path):
    path = str(tmp_path / dataset.DATASET_FILE)
    frames = _frames(7)
    cfg = {"camera": {"width_px": 6, "height_px": 4}}
    with dataset.DepthDatasetWriter(path, DEPTH_SHAPE, config=cfg, terrain_type_names=["a"] * 6,
                                    chunk_size_bytes=4096) as w:
        w.write_batch(frames)
    return path, frames, cfg


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_round_trip_is_bit_exact(tmp_path, compression):
    path = str(tmp_path / "d.mcap")
    frames = _frames(5, seed=1)
    with dataset.DepthDatasetWriter(path, DEPTH_SHAPE, config={"k": 1}, compression=compression) as w:
        w.write_batch(frames)
    back, meta = dataset.read_dataset(path)
    assert meta["num_frames"] == 5 and meta["depth_shape"] == DEPTH_SHAPE and meta["config"] == {"k": 1}
    assert set(back) == set(dataset.FRAME_FIELDS)
    for k, v in frames.items():
        assert back[k].dtype == dataset.FRAME_FIELDS[k][0], k
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    assert not os.path.exists(path + ".tmp")


def test_abort_leaves_no_file(tmp_path):
    path = str(tmp_path / "d.mcap")
    with pytest.raises(RuntimeError):
        with dataset.DepthDatasetWriter(path, DEPTH_SHAPE) as w:
            w.write_batch(_frames(2))
            raise RuntimeError("boom")
    assert not os.path.exists(path) and not os.path.exists(path + ".tmp")


def test_writer_rejects_nan_and_wrong_shape(tmp_path):
    w = dataset.DepthDatasetWriter(str(tmp_path / "d.mcap"), DEPTH_SHAPE)
    frame = {k: v[0] for k, v in _frames(1).items()}
    with pytest.raises(ValueError, match="non-finite"):
        w.write_frame(frame | {"height_gt": np.full(grid.HEIGHTMAP_SHAPE, np.nan, np.float32)})
    with pytest.raises(ValueError, match="shape"):
        w.write_frame(frame | {"depth_m": np.zeros((3, 3), np.float32)})
    with pytest.raises(KeyError, match="unknown"):
        w.write_frame(frame | {"typo": 1})
    w.abort()


@pytest.mark.parametrize("keep_fraction", [0.5, 0.97])
def test_truncated_file_gives_clear_error(written, keep_fraction):
    path, _, _ = written
    data = open(path, "rb").read()
    with open(path, "wb") as f:
        f.write(data[: int(len(data) * keep_fraction)])
    with pytest.raises(dataset.DatasetError, match=r"depth\.mcap.*re-run stage 02"):
        dataset.read_dataset(path)


def test_corrupted_byte_gives_clear_error(written):
    path, _, _ = written
    data = bytearray(open(path, "rb").read())
    data[len(data) // 3] ^= 0xFF  # inside a compressed chunk: CRC or decompression fails
    open(path, "wb").write(bytes(data))
    with pytest.raises(dataset.DatasetError, match=r"depth\.mcap"):
        dataset.read_dataset(path)


def test_missing_file_error_names_it(tmp_path):
    with pytest.raises(dataset.DatasetError, match="nope.mcap.*not found"):
        dataset.read_dataset(str(tmp_path / "nope.mcap"))


def test_checksums_reject_modified_file(written):
    path, frames, _ = written
    d = os.path.dirname(path)
    sums = dataset.write_checksums(d)
    assert sums[dataset.DATASET_FILE] == fileio.sha256_file(path)
    dataset.verify_checksums(d)
    with open(path, "ab") as f:
        f.write(b"x")
    with pytest.raises(dataset.DatasetError, match="sha256"):
        dataset.verify_checksums(d)


def test_split_episodes_disjoint_cover_and_deterministic():
    eps = np.repeat(np.arange(20), 4)
    s = dataset.split_episodes(eps, (0.8, 0.1, 0.1), seed=3)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (16, 2, 2)
    assert sorted(s["train"] + s["val"] + s["test"]) == list(range(20))
    assert s == dataset.split_episodes(eps, (0.8, 0.1, 0.1), seed=3)
    idx = dataset.split_frame_indices(eps, s, "val")
    assert len(idx) == 8 and set(eps[idx]) == set(s["val"])
    small = dataset.split_episodes(np.arange(3), seed=0)  # tiny smoke runs still get every split
    assert all(len(v) == 1 for v in small.values())


def test_iter_batches_covers_indices_once():
    frames = _frames(7)
    seen = np.concatenate([b["sim_time_ns"] for b in dataset.iter_batches(frames, np.arange(7), 3, seed=0)])
    assert sorted(seen.tolist()) == frames["sim_time_ns"].tolist()
    assert [len(b["episode_id"])
            for b in dataset.iter_batches(frames, np.arange(7), 3, drop_last=True)] == [3, 3]


def test_load_dataset_dir(written):
    path, frames, _ = written
    d = os.path.dirname(path)
    splits = dataset.split_episodes(frames["episode_id"], seed=0)
    fileio.write_json_atomic(os.path.join(d, dataset.SPLITS_FILE), {"episodes": splits})
    dataset.write_checksums(d)
    back, meta, s = dataset.load_dataset_dir(d)
    assert s == splits and meta["terrain_type_names"] == ["a"] * 6
    np.testing.assert_array_equal(back["depth_m"], frames["depth_m"])


def _summary_topics(path: str) -> dict[str, tuple[str, str, str]]:
    """topic -> (schema name, schema encoding, message encoding), read with the plain mcap reader."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    return {c.topic: (summary.schemas[c.schema_id].name, summary.schemas[c.schema_id].encoding,
                      c.message_encoding)
            for c in summary.channels.values()}


def _messages(path: str, topic: str) -> list[dict]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[topic])]


def _pixels(msg: dict, dtype: str) -> np.ndarray:
    """Decode a foxglove.RawImage JSON message the way Foxglove does: base64 bytes, rows of ``step`` bytes."""
    raw = np.frombuffer(base64.b64decode(msg["data"]), np.uint8).reshape(msg["height"], msg["step"])
    return raw.view(dtype)[:, : msg["width"]]


def test_foxglove_sees_known_schemas(written):
    """Foxglove picks panels by schema name: every image is foxglove.RawImage, the pose foxglove.PoseInFrame,
    all as JSON with JSON schemas (the encodings Foxglove reads for these names)."""
    path, _, _ = written
    topics = _summary_topics(path)
    names = {t: v[0] for t, v in topics.items()}
    assert names == {"/depth": "foxglove.RawImage", "/height_raw": "foxglove.RawImage",
                     "/height_mask": "foxglove.RawImage", "/height_gt": "foxglove.RawImage",
                     "/preview/height_raw": "foxglove.RawImage", "/preview/height_gt": "foxglove.RawImage",
                     "/base_pose": "foxglove.PoseInFrame", "/frame_info": "gaphl.DepthFrameInfo"}
    assert all(v[1:] == ("jsonschema", "json") for v in topics.values()), topics


def test_raw_images_decode_like_foxglove(written):
    """Width, height, step and encoding describe the payload; the values come back exactly."""
    path, frames, _ = written
    h, w = grid.HEIGHTMAP_SHAPE
    for topic, field, enc, dtype, shape in [("/depth", "depth_m", "32FC1", "<f4", DEPTH_SHAPE),
                                            ("/height_gt", "height_gt", "32FC1", "<f4", (h, w)),
                                            ("/height_raw", "height_raw", "32FC1", "<f4", (h, w))]:
        msgs = _messages(path, topic)
        assert len(msgs) == 7
        m = msgs[2]
        assert (m["encoding"], m["height"], m["width"], m["step"]) == (enc, shape[0], shape[1],
                                                                       shape[1] * 4), topic
        assert m["frame_id"] == f"env0{topic}" and m["timestamp"] == {"sec": 1, "nsec": 434_567_891}
        np.testing.assert_array_equal(_pixels(m, dtype), frames[field][2], err_msg=topic)
    mask = _messages(path, "/height_mask")[2]
    assert (mask["encoding"], mask["step"]) == ("mono8", w)
    # white = valid
    np.testing.assert_array_equal(_pixels(mask, "u1"), np.where(frames["height_mask"][2], 255, 0))


def test_preview_images_show_heights_as_grey_levels(written):
    path, frames, _ = written
    lo, hi = grid.HEIGHT_RANGE_M
    raw = _messages(path, "/preview/height_raw")[4]
    gt = _messages(path, "/preview/height_gt")[4]
    assert (raw["encoding"], raw["height"], raw["width"], raw["step"]) == ("mono8", *grid.HEIGHTMAP_SHAPE, 17)
    raw_px, gt_px = _pixels(raw, "u1"), _pixels(gt, "u1")
    mask = frames["height_mask"][4]
    assert np.all(raw_px[~mask] == 0) and np.all(raw_px[mask] >= 1)  # 0 = hole
    np.testing.assert_array_equal(gt_px, dataset.height_preview(frames["height_gt"][4]))
    assert np.all(gt_px >= 1)
    np.testing.assert_allclose(lo + (gt_px - 1) / 254 * (hi - lo), np.clip(frames["height_gt"][4], lo, hi),
                               atol=(hi - lo) / 254 / 2 + 1e-6)


def test_height_preview_mapping_by_hand():
    lo, hi = grid.HEIGHT_RANGE_M  # (-1.5, 0.5): 254 levels over 2 m
    h = np.array([[lo, hi, (lo + hi) / 2, lo - 1.0, hi + 1.0, 0.0]], np.float32)
    assert dataset.height_preview(h).tolist() == [[1, 255, 128, 1, 255, 191]]
    valid = np.array([[True, False, True, True, True, False]])
    assert dataset.height_preview(h, valid).tolist() == [[1, 0, 128, 1, 255, 0]]


def test_pose_is_a_foxglove_pose_in_frame(written):
    path, frames, _ = written
    m = _messages(path, "/base_pose")[3]
    p, q = m["pose"]["position"], m["pose"]["orientation"]
    assert m["frame_id"] == "world"
    np.testing.assert_array_equal(np.float32([p["x"], p["y"], p["z"]]), frames["base_pos_m"][3])
    np.testing.assert_array_equal(np.float32([q["w"], q["x"], q["y"], q["z"]]), frames["base_quat_wxyz"][3])


def test_frame_info_labels(written):
    path, frames, _ = written
    infos = _messages(path, "/frame_info")
    assert [i["episode_id"] for i in infos] == frames["episode_id"].tolist()
    assert infos[1]["terrain_type_name"] == "a" and infos[1]["command"] == frames["command"][1].tolist()


def _write_format_1(path: str, frames: dict[str, np.ndarray], format_version: str = "1") -> None:
    """A file laid out as format 1 wrote it (gaphl before the Foxglove previews): the six data channels, the
    mask as mono8 0/1, no /preview/* channels. Schema bodies are minimal: the reader never reads them."""
    from mcap.writer import CompressionType, Writer

    n = len(frames["episode_id"])
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="", library="gaphl")
        schema = {name: w.register_schema(name, "jsonschema",
                                          json.dumps({"title": name, "type": "object"}).encode())
                  for name in ("foxglove.RawImage", "foxglove.PoseInFrame", "gaphl.DepthFrameInfo")}
        images = {"/depth": ("depth_m", "32FC1", "<f4"), "/height_raw": ("height_raw", "32FC1", "<f4"),
                  "/height_mask": ("height_mask", "mono8", "u1"), "/height_gt": ("height_gt", "32FC1", "<f4")}
        chan = {t: w.register_channel(t, "json", schema["foxglove.RawImage"]) for t in images}
        chan["/base_pose"] = w.register_channel("/base_pose", "json", schema["foxglove.PoseInFrame"])
        chan["/frame_info"] = w.register_channel("/frame_info", "json", schema["gaphl.DepthFrameInfo"])
        for i in range(n):
            t_ns = int(frames["sim_time_ns"][i])
            stamp = {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}

            def add(topic, msg, t_ns=t_ns, i=i):
                w.add_message(chan[topic], log_time=t_ns, publish_time=t_ns, sequence=i,
                              data=json.dumps(msg).encode())

            for topic, (field, enc, dtype) in images.items():
                a = frames[field][i].astype(dtype)  # the mask: bool -> 0/1
                add(topic, {"timestamp": stamp, "frame_id": f"env0{topic}", "width": a.shape[1],
                            "height": a.shape[0],
                            "encoding": enc, "step": a.shape[1] * a.itemsize,
                            "data": base64.b64encode(a.tobytes()).decode()})
            pos, q = frames["base_pos_m"][i].tolist(), frames["base_quat_wxyz"][i].tolist()
            add("/base_pose", {"timestamp": stamp, "frame_id": "world", "pose": {
                "position": dict(zip("xyz", pos, strict=True)),
                "orientation": {"x": q[1], "y": q[2], "z": q[3], "w": q[0]}}})
            add("/frame_info", {"frame_index": i, "episode_id": int(frames["episode_id"][i]),
                                "env_id": int(frames["env_id"][i]),
                                "terrain_type": int(frames["terrain_type"][i]),
                                "terrain_type_name": "a", "terrain_level": int(frames["terrain_level"][i]),
                                "command": frames["command"][i].tolist()})
        w.add_metadata(dataset.METADATA_NAME, {
            "format_version": format_version, "num_frames": str(n),
            "depth_shape": json.dumps(list(DEPTH_SHAPE)),
            "terrain_type_names": json.dumps(["a"] * 6), "config": json.dumps({"old": True})})
        w.finish()


def test_format_1_file_still_reads(tmp_path):
    path = str(tmp_path / dataset.DATASET_FILE)
    frames = _frames(4, seed=2)
    _write_format_1(path, frames)
    back, meta = dataset.read_dataset(path)
    assert meta["format_version"] == 1 and meta["num_frames"] == 4 and meta["config"] == {"old": True}
    for k, v in frames.items():
        assert back[k].dtype == dataset.FRAME_FIELDS[k][0], k
        np.testing.assert_array_equal(back[k], v, err_msg=k)


def test_newer_format_is_rejected_clearly(tmp_path):
    path = str(tmp_path / dataset.DATASET_FILE)
    _write_format_1(path, _frames(2), format_version="99")
    with pytest.raises(dataset.DatasetError, match=r"format 99.*reads \[1, 2\]"):
        dataset.read_dataset(path)
