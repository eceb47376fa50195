"""phrvla's uint8 decode gives exactly the frames of `LeRobotDataset` items, for any piece of an episode."""

from __future__ import annotations

import pytest
import torch
from conftest import FRONT, LENGTHS, REPO_ID, WRIST

from phrvla.dataset import LeRobotSource


@pytest.mark.parametrize("root", ["dataset_root", "image_dataset_root"])  # video cameras; an image camera
def test_decoded_pieces_equal_lerobot_dataset_items(root, request):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    images, root = root == "image_dataset_root", request.getfixturevalue(root)
    ds = LeRobotDataset(REPO_ID, root=root)
    src = LeRobotSource(REPO_ID, root)
    try:
        for cam in (WRIST, FRONT):
            items = torch.stack([ds[i][cam] for i in range(len(ds))])  # (N, 3, H, W) float in [0, 1]
            for ep in src.episodes:
                truth = items[ep.first : ep.last + 1]
                pieces = [(0, ep.length), (1, 4), (ep.length - 1, ep.length)]  # whole, inside, last frame
                for start, stop in pieces:
                    frames = src.decode(ep, cam, start, stop)
                    assert frames.dtype == torch.uint8 and frames.shape == truth[start:stop].shape
                    assert torch.equal(frames.float() / 255.0, truth[start:stop])
        assert len(src.episodes) == len(LENGTHS) > 1  # episodes share a video file: offsets matter
        stored = "image" if images else "video"
        assert (src.cameras[WRIST].stored_as, src.cameras[FRONT].stored_as) == (stored, "video")
        assert len(set(src._data_paths.values())) == (3 if images else 0)  # images in each episode's own data file
    finally:
        src.close()


def test_timestamps_beyond_the_tolerance_are_refused(dataset_root):
    from lerobot.datasets.video_utils import FrameTimestampError

    src = LeRobotSource(REPO_ID, dataset_root)
    try:
        src._timestamps = src._timestamps + 0.4 / src.fps  # between two frames: no frame within 1e-4 s
        with pytest.raises(FrameTimestampError, match="from the nearest decodable frame"):
            src.decode(src.episodes[1], WRIST, 0, 3)
    finally:
        src.close()
