"""Avatars: the HeadModel interface, their own morphology, the shared action-unit semantics."""

import numpy as np
import pytest

from facecast.errors import UsageError
from facecast.studio.avatars import AVATAR_NAMES, make_avatar
from facecast.studio.expressions import N_AUS, weights_from_dict
from facecast.studio.head import make_head, sample_identity


def _morphology(lm):
    """Scale-free shape descriptors from the 68 landmarks."""
    d = lambda i, j: np.linalg.norm(lm[i] - lm[j])  # noqa: E731
    io = d(36, 45)
    return np.array([
        d(36, 39) / io,                                   # eye width
        np.linalg.norm(lm[37] - lm[41]) / io,             # eye opening
        (lm[27, 1] - lm[8, 1]) / io,                      # face length
        d(4, 12) / d(0, 16),                              # jaw width against the upper face
        d(48, 54) / io,                                   # mouth width
        (lm[27, 1] - lm[30, 1]) / io,                     # nose length
        d(31, 35) / io,                                   # nose width
    ])


@pytest.fixture(scope="module")
def avatars():
    return {name: make_avatar(name) for name in AVATAR_NAMES}


def test_avatars_exist_with_the_paper_size(avatars):
    assert len(AVATAR_NAMES) >= 3
    for name, a in avatars.items():
        assert 2400 <= a.n_vertices <= 3200, (name, a.n_vertices)
        assert a.landmarks(np.zeros(N_AUS)).shape == (68, 3)
        assert a.texture.shape[2] == 3
    assert make_avatar(AVATAR_NAMES[0]) is avatars[AVATAR_NAMES[0]]


def test_unknown_avatar_lists_the_names():
    with pytest.raises(UsageError) as e:
        make_avatar("goblin")
    for name in AVATAR_NAMES:
        assert name in str(e.value)


def test_avatars_differ_from_humans_and_each_other(avatars):
    humans = [_morphology(make_head(sample_identity(np.random.default_rng(s)), density=0.5).landmarks(
        np.zeros(N_AUS))) for s in (11, 12)]
    av = {n: _morphology(a.landmarks(np.zeros(N_AUS))) for n, a in avatars.items()}
    spread = np.abs(humans[0] - humans[1])
    for n, m in av.items():
        for h in humans:
            rel = np.abs(m - h) / np.abs(h)
            assert rel.max() > 0.3, (n, rel)
    names = list(av)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            rel = np.abs(av[names[i]] - av[names[j]]) / np.abs(av[names[j]])
            assert rel.max() > 0.3, (names[i], names[j], rel)
    assert spread.max() < 0.3
    assert np.mean(avatars["cartoon"].texture) != pytest.approx(np.mean(avatars["ogre"].texture), abs=5)


@pytest.mark.parametrize("name", AVATAR_NAMES)
def test_avatar_action_units_keep_their_meaning(avatars, name):
    a = avatars[name]
    lm0 = a.landmarks(np.zeros(N_AUS))
    lm_jaw = a.landmarks(weights_from_dict({"jaw_open": 1.0}))
    assert np.linalg.norm(lm_jaw[62] - lm_jaw[66]) > 0.01 > np.linalg.norm(lm0[62] - lm0[66])
    lm_eyes = a.landmarks(weights_from_dict({"eye_close_left": 1.0, "eye_close_right": 1.0}))
    for i, j in ((37, 41), (38, 40), (43, 47), (44, 46)):
        assert np.linalg.norm(lm0[i] - lm0[j]) > 0.003
        assert np.linalg.norm(lm_eyes[i] - lm_eyes[j]) < 1e-6
    smile = a.landmarks(weights_from_dict({"lip_corner_pull_left": 1.0, "lip_corner_pull_right": 1.0}))
    assert smile[48, 1] > lm0[48, 1] + 0.003 and smile[54, 1] > lm0[54, 1] + 0.003
