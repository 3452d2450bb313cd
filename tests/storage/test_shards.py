import numpy as np
import pytest
import zarr

from storage import schema
from storage.location import Location
from storage.shards import ShardReader, ShardWriter
from tests.storage.synthetic_frames import random_frame


def write_shard(location, shard_id, frames, commit=True):
    writer = ShardWriter(location, shard_id, len(frames), *frames[0].shape)
    for i, frame in enumerate(frames):
        writer.add(frame, scene_index=i // 2, view_index=i % 2)
    return writer.commit(seed=7) if commit else None


def test_round_trip_through_reader_and_plain_zarr(tmp_path):
    rng = np.random.default_rng(0)
    frames = [random_frame(rng) for _ in range(4)]
    location = Location(str(tmp_path))
    record = write_shard(location, 3, frames)
    assert record["n_frames"] == 4 and record["n_instances"] == 12
    reader = ShardReader(location, 3)
    for i, frame in enumerate(frames):
        back = reader.frame(i)
        assert np.array_equal(back.rgb, frame.rgb) and np.array_equal(back.instance, frame.instance)
        assert np.array_equal(back.amodal_bits, frame.amodal_bits) and np.array_equal(back.xyz, frame.xyz)
        assert np.abs(back.depth - frame.depth).max() <= 0.5e-4 + 1e-7  # half a 0.1 mm step
        assert [g.obj_id for g in back.instances] == [g.obj_id for g in frame.instances]
        assert np.allclose(back.instances[1].T_m2c, frame.instances[1].T_m2c)
        assert back.instances[0].bbox_obj == (1, 2, 3, 4)
    assert reader.scene_index(3) == 1 and reader.view_index(3) == 1
    # the documented schema, read with plain zarr
    group = zarr.open_group(str(tmp_path / schema.shard_group(3)), mode="r")
    assert group.attrs["format_version"] == schema.FORMAT_VERSION
    assert group["rgb"].shape == (4, 24, 32, 3) and group["rgb"].chunks == (1, 24, 32, 3)
    assert group["depth"].dtype == np.uint16 and group["instances/T_m2c"].shape == (12, 4, 4)
    assert reader.checksums() == record["checksums"]


def test_uncommitted_shard_is_invisible_and_rewritten(tmp_path):
    rng = np.random.default_rng(1)
    location = Location(str(tmp_path))
    frames = [random_frame(rng) for _ in range(2)]
    write_shard(location, 0, frames, commit=False)
    with pytest.raises(FileNotFoundError, match="not committed"):
        ShardReader(location, 0)
    record = write_shard(location, 0, frames)
    assert ShardReader(location, 0).checksums() == record["checksums"]


def test_writer_refuses_wrong_counts_and_deep_depth(tmp_path):
    rng = np.random.default_rng(2)
    location = Location(str(tmp_path))
    writer = ShardWriter(location, 0, 2, 24, 32)
    writer.add(random_frame(rng), scene_index=0, view_index=0)
    with pytest.raises(ValueError, match="1 frames written, 2 planned"):
        writer.commit(seed=0)
    far = random_frame(rng)
    far.depth[0, 0] = 7.0
    with pytest.raises(ValueError, match="exceeds"):
        writer.add(far, scene_index=0, view_index=1)


def test_same_frames_same_checksums_on_a_url(tmp_path):
    rng = np.random.default_rng(3)
    frames = [random_frame(rng) for _ in range(2)]
    a = write_shard(Location(str(tmp_path / "a")), 0, frames)
    b = write_shard(Location(f"file://{tmp_path}/b"), 0, frames)
    assert a["checksums"] == b["checksums"]
    memory = Location("memory://poseforge-test/run")
    c = write_shard(memory, 0, frames)
    assert c["checksums"] == a["checksums"]
    assert ShardReader(memory, 0).frame(1).instances[2].obj_id == frames[1].instances[2].obj_id


def test_codec_changes_bytes_at_rest_but_not_checksums(tmp_path):
    rng = np.random.default_rng(5)
    frames = [random_frame(rng) for _ in range(2)]
    records = {}
    for codec in schema.CODECS:
        location = Location(str(tmp_path / codec))
        writer = ShardWriter(location, 0, len(frames), *frames[0].shape, codec=codec, clevel=3)
        for i, frame in enumerate(frames):
            writer.add(frame, scene_index=0, view_index=i)
        records[codec] = writer.commit(seed=0)
        blosc = zarr.open_group(str(tmp_path / codec / schema.shard_group(0)), mode="r")["rgb"].metadata.codecs[-1]
        assert blosc.cname.value == codec
        assert ShardReader(location, 0).checksums() == records[codec]["checksums"]
    assert records["lz4"]["checksums"] == records["zstd"]["checksums"]
    assert all(v.startswith("crc32:") for v in records["lz4"]["checksums"].values())
