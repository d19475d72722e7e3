"""The grid drawer's batched pose motions equal the one-pose motions AvatarDrawer applies."""

import numpy as np

from services.renderer.grid import pose_motion, pose_motions


def test_pose_motions_equal_pose_motion_of_each():
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-1, 1, (8, 3)), rng.uniform(-0.1, 0.1, (8, 2)),
                             [0.0, -1.0, 0.3, 0.5, 1.0, 1.7, 2.0, 5.0]])
    R, t, s = pose_motions(poses)
    assert R.shape == (8, 3, 3) and t.shape == (8, 3) and s.shape == (8,)
    for i, pose in enumerate(poses):
        R1, t1, s1 = pose_motion(pose)
        assert np.allclose(R[i], R1, atol=1e-12) and np.array_equal(t[i], t1) and s[i] == s1
