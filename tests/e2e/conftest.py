"""Fixtures of the end-to-end tests: a router process and a tiny enrolment."""

from __future__ import annotations

import numpy as np
import pytest
from e2e_helpers import free_port, start_router, stop_process


@pytest.fixture
def router_endpoint():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_router(endpoint)
    try:
        yield endpoint
    finally:
        stop_process(proc)


@pytest.fixture(scope="session")
def enrolled(tmp_path_factory):
    """A cartoon avatar and the synthetic gamer ``gamer1`` enrolled at small sizes.

    Returns (avatars_dir, profiles_dir, profile)."""
    from enroll.avatar import avatar_dir, save_avatar
    from enroll.enrolment import (
        EnrolSettings,
        capture_synthetic_keys,
        enrol_avatar,
        enrol_player,
        key_expressions,
        synthetic_gamer,
    )
    from enroll.profile import save_profile

    root = tmp_path_factory.mktemp("enrolled")
    settings = EnrolSettings(k=10, hdb_frames=120, generic_identities=2, generic_expressions=2,
                             budget_warps=0, pop_size=30)
    keys = key_expressions(root / "cache", settings, quiet=True)
    cartoon = enrol_avatar("cartoon", keys, settings, quiet=True)
    avatars_dir = root / "avatars"
    save_avatar(cartoon, avatar_dir(avatars_dir, "cartoon"))
    head, style = synthetic_gamer(0)
    rng = np.random.default_rng(5)
    caps = capture_synthetic_keys(head, style, keys.weights, rng)
    enrolment = enrol_player("gamer1", [cartoon], caps, root / "cache", settings, rng, "truth",
                             quiet=True)
    profiles_dir = root / "profiles"
    save_profile(enrolment.profile, profiles_dir)
    return avatars_dir, profiles_dir, enrolment.profile
