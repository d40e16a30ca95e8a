"""A small random but well-formed Bundle, for tests that need one without mapping anything."""

import numpy as np

from onepose.core.bundle import Bundle


def make_bundle(seed: int = 0) -> Bundle:
    rng = np.random.default_rng(seed)
    P, n_images, D = 30, 3, 64
    lengths = rng.integers(2, 4, P)
    T = int(lengths.sum())
    per_image = 40
    return Bundle(
        points3d=rng.normal(size=(P, 3)).astype(np.float32),
        point_descriptors=rng.normal(size=(P, D)).astype(np.float32),
        track_offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        track_images=rng.integers(0, n_images, T).astype(np.int32),
        track_keypoints=rng.integers(0, per_image, T).astype(np.int32),
        track_descriptors=rng.normal(size=(T, D)).astype(np.float32),
        view_track_descriptors=rng.normal(size=(2, T, D)).astype(np.float16),
        image_offsets=np.arange(0, (n_images + 1) * per_image, per_image).astype(np.int64),
        keypoints=rng.uniform(0, 512, (n_images * per_image, 2)).astype(np.float32),
        descriptors=rng.normal(size=(n_images * per_image, D)).astype(np.float16),
        keypoint_point3d=rng.integers(-1, P, n_images * per_image).astype(np.int32),
        image_K=np.stack([np.eye(3)] * n_images),
        image_T_cam_obj=np.stack([np.eye(4)] * n_images),
        image_global=rng.normal(size=(n_images, 8)).astype(np.float32),
        vlad_codebook=rng.normal(size=(4, D)).astype(np.float32),
        box_min=-np.ones(3),
        box_max=np.ones(3),
        meta={
            "name": "test",
            "features": {"name": "xfeat", "max_keypoints": 2048, "detection_threshold": None},
            "crop_size": 512,
            "views": [{"roll_deg": 90.0, "scale": 1.0}, {"roll_deg": 180.0, "scale": 1.0}],
        },
    )
