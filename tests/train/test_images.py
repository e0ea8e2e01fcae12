"""Image observations: frames from the warehouse through a conv encoder into the policy."""

import h5py
import numpy as np
import pytest
import torch

from tests.fixtures.ingested import ingest_file, ingest_robomimic
from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.train.conftest import LENGTHS
from tests.train.test_trainer import small_config
from zsbr.errors import ZsbrError
from zsbr.train import checkpoint, run_dir
from zsbr.train.image_encoder import ImageEncoder, SpatialSoftmax
from zsbr.train.selection import select
from zsbr.train.sequences import SequenceDataset
from zsbr.train.steps import StepsReader
from zsbr.train.trainer import train

DATASET = "img"
SIZE = 16


@pytest.fixture
def image_data(warehouse, tmp_path):
    ingest_robomimic(
        warehouse, tmp_path, DATASET, lengths=LENGTHS, image_size=SIZE, cameras=("agentview", "robot0_eye_in_hand")
    )
    return warehouse, tmp_path / f"{DATASET}.hdf5"


def image_config(steps=40, cameras=("agentview",)):
    spec = small_config("all", steps=steps).to_dict()
    spec["dataset"] = DATASET
    spec["data"]["cameras"] = list(cameras)
    spec["policy"].update(conv_channels=[8, 8], keypoints=4, image_feature_dim=8)
    return type(small_config()).from_dict(spec)


def test_batches_carry_each_steps_stored_frame_padded_like_the_observations(image_data):
    warehouse, path = image_data
    selection = select(warehouse, DATASET, "all")
    reader = StepsReader(warehouse, DATASET, ("robot0_eef_pos",), ("agentview", "robot0_eye_in_hand"))
    data = SequenceDataset(reader, selection.num_steps, seq_length=4, batch_size=8, max_resident_steps=30)
    assert data.image_shapes == {"agentview": (SIZE, SIZE, 3), "robot0_eye_in_hand": (SIZE, SIZE, 3)}
    with h5py.File(path) as f:
        stored = {
            (f"demo_{i}", tuple(np.asarray(f[f"data/demo_{i}/obs/robot0_eef_pos"][t], np.float32))): (i, t)
            for i, n in enumerate(LENGTHS)
            for t in range(n)
        }
        frames = {
            c: [f[f"data/demo_{i}/obs/{c}_image"][:] for i in range(len(LENGTHS))]
            for c in ("agentview", "robot0_eye_in_hand")
        }
    checked = 0
    for batch in data.epoch(np.random.default_rng(0)):  # streamed: 65 steps in chunks of <= 30
        for b in range(len(batch.obs)):
            first = [(k, v) for k, v in stored.items() if k[1] == tuple(batch.obs[b, 0])]
            assert len(first) == 1
            i, t = first[0][1]
            for s in range(4):
                step = min(t + s, LENGTHS[i] - 1)  # padding repeats the last step's frame
                for camera, episode_frames in frames.items():
                    assert np.array_equal(batch.images[camera][b, s], episode_frames[i][step])
                assert batch.mask[b, s] == (t + s < LENGTHS[i])
            checked += 1
    assert checked == sum(LENGTHS)


def test_spatial_softmax_finds_where_each_map_peaks():
    maps = torch.full((1, 2, 5, 9), -50.0)
    maps[0, 0, 4, 0] = 50.0  # bottom left
    maps[0, 1, 2, 8] = 50.0  # middle right
    keypoints = SpatialSoftmax()(maps)
    assert torch.allclose(keypoints, torch.tensor([[-1.0, 1.0, 1.0, 0.0]]), atol=1e-4)


def test_the_image_encoder_keeps_leading_dims_and_passes_gradients():
    encoder = ImageEncoder((8, 8, 8), keypoints=4, feature_dim=6)
    frames = torch.randint(0, 256, (2, 3, SIZE, SIZE, 3), dtype=torch.uint8)
    features = encoder(frames)
    assert features.shape == (2, 3, 6)
    features.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in encoder.parameters())
    assert torch.allclose(encoder(frames[1:2, 2:3]), features[1:2, 2:3], atol=1e-6)


@pytest.mark.slow
def test_an_image_policy_trains_lowers_the_loss_and_reloads_bit_identically(image_data, tmp_path):
    warehouse, _ = image_data
    out = tmp_path / "run"
    summary = train(warehouse, image_config(steps=60), out, progress=False)
    assert summary["final_epoch_loss"] < summary["first_epoch_loss"] - 0.5
    ckpt = checkpoint.load(out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT)
    assert ckpt.policy.image_shapes == {"agentview": (SIZE, SIZE, 3)}
    assert any(name.startswith("encoders.agentview.") for name in ckpt.policy.state_dict())
    again = checkpoint.load(out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT)
    obs = torch.randn(2, 4, sum(ckpt.policy.obs_dims.values()))
    images = {"agentview": torch.randint(0, 256, (2, 4, SIZE, SIZE, 3), dtype=torch.uint8)}
    a, _ = ckpt.policy(obs, images=images)
    b, _ = again.policy(obs, images=images)
    assert torch.equal(a.means, b.means) and torch.equal(a.logits, b.logits)
    other = {"agentview": torch.randint(0, 256, (2, 4, SIZE, SIZE, 3), dtype=torch.uint8)}
    assert not torch.equal(ckpt.policy(obs, images=other)[0].means, a.means)  # the frames matter


def test_image_policies_refuse_unknown_cameras_and_frames_missing_at_some_steps(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "img.hdf5", lengths=LENGTHS, image_size=SIZE, cameras=("agentview",))
    with h5py.File(path, "a") as f:  # demo_1 keeps only its last frame, as `zsbr render --frames last` writes
        demo = f["data/demo_1"]
        last = demo["obs/agentview_image"][-1:]
        del demo["obs/agentview_image"], demo["next_obs/agentview_image"]
        demo.create_dataset("frames/agentview_image", data=last)
        demo.create_dataset("frames/agentview_step_index", data=np.array([LENGTHS[1] - 1]))
    ingest_file(warehouse, path, DATASET)
    with pytest.raises(ZsbrError, match=r"no frames of camera\(s\) \['frontview'\] \(its cameras: \['agentview'\]\)"):
        train(warehouse, image_config(cameras=("frontview",)), tmp_path / "a", progress=False)
    with pytest.raises(ZsbrError, match="demo_1: camera 'agentview' has frames for 1 of its 12 steps"):
        train(warehouse, image_config(), tmp_path / "b", progress=False)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
