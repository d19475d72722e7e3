"""Fixtures shared by the unit and end-to-end tests: one small enrolment built once per run, a
``facecast router`` child on loopback, and player stand-ins publishing through it."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest

from facecast.net import free_port
from facecast.testing.processes import start_router

if TYPE_CHECKING:
    from enroll.avatar import AvatarModel
    from enroll.database import KeyExpressions
    from enroll.enrolment import Enrolment, EnrolSettings


def _gamer_head(seed=0):
    from enroll.enrolment import synthetic_gamer

    return synthetic_gamer(0)[0]


@pytest.fixture
def gamer_actor(monkeypatch):
    """Studio heads take seconds each: the synthetic gamer's head doubles as the H-database actor."""
    from enroll import database

    monkeypatch.setattr(database, "actor_head", _gamer_head)


@pytest.fixture(scope="session")
def enrol_cache(tmp_path_factory) -> Path:
    """One enrolment cache for the whole run. Every H-database in it has the synthetic gamer's head
    as its actor: build into it only with that head in place (the ``gamer_actor`` fixture)."""
    return tmp_path_factory.mktemp("enrol-cache")


@dataclass(frozen=True, eq=False)
class SmallEnrolment:
    """The cartoon avatar and the synthetic gamer ``gamer1`` enrolled at small sizes, saved under
    ``avatars_dir`` and ``profiles_dir``. ``gamer``: synthetic_gamer(0) as (head, style);
    ``enrolment``: enrol_player's outcome for the captures drawn with default_rng([0, 5])."""

    settings: EnrolSettings
    cache: Path
    gamer: tuple
    keys: KeyExpressions
    cartoon: AvatarModel
    enrolment: Enrolment
    avatars_dir: Path
    profiles_dir: Path

    @property
    def profile(self):
        return self.enrolment.profile


@pytest.fixture(scope="session")
def small_enrolment(tmp_path_factory, enrol_cache) -> SmallEnrolment:
    """The one small enrolment of the run (H-database, key expressions, cartoon avatar, gamer1)."""
    from enroll import database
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

    settings = EnrolSettings(k=8, hdb_frames=80, hdb_variance=0.995, generic_identities=2,
                             generic_expressions=2, budget_warps=0, pop_size=30)
    gamer = synthetic_gamer(0)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(database, "actor_head", lambda seed=0: gamer[0])
        keys = key_expressions(enrol_cache, settings, quiet=True)
    cartoon = enrol_avatar("cartoon", keys, settings, quiet=True)
    head, style = gamer
    rng = np.random.default_rng([0, 5])
    caps = capture_synthetic_keys(head, style, keys.weights, rng)
    enrolment = enrol_player("gamer1", [cartoon], caps, enrol_cache, settings, rng, "truth", quiet=True)
    root = tmp_path_factory.mktemp("enrolled")
    save_avatar(cartoon, avatar_dir(root / "avatars", "cartoon"))
    save_profile(enrolment.profile, root / "profiles")
    return SmallEnrolment(settings=settings, cache=enrol_cache, gamer=gamer, keys=keys, cartoon=cartoon,
                          enrolment=enrolment, avatars_dir=root / "avatars", profiles_dir=root / "profiles")


@pytest.fixture
def router_endpoint():
    """A ``facecast router`` child process on a free loopback port: its endpoint. It must stop cleanly."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(endpoint)
    try:
        yield endpoint
    finally:
        code = router.stop()
    assert code == 0 and "stopped" in router.stdout, router.tail()


class PlayerStandIn:
    """A player process stand-in: its own zenoh client session on ``endpoint``, its liveliness token
    and profile queryable under ``session``/``name`` and, given ``rate``, seeded Frames at ``rate`` Hz
    (bench.impair.publish) until ``close``. ``bus`` and ``key`` let a test put its own frames.

    The session lives in the stand-in's thread, so it may wait for a router that is not up yet
    (``connect_timeout=None`` with ``wait=False``); ``delay_s``: how long after the session opened
    it appears. The profile is bench_profile(name, n_aus, default_rng(seed)) unless given."""

    def __init__(self, endpoint: str, session: str, name: str, n_aus: int, *, seed: int = 0,
                 profile=None, rate: float | None = None, connect_timeout: float | None = 0.0,
                 delay_s: float = 0.0, wait: bool = True, timeout: float = 30.0) -> None:
        from bench.stream import bench_profile
        from protocol.keys import frame_key

        self.name = name
        self.key = frame_key(session, name)
        self.profile = profile or bench_profile(name, n_aus, np.random.default_rng(seed))
        self.bus = None
        self.opened, self.ready, self.stop = threading.Event(), threading.Event(), threading.Event()
        self.errors: list[BaseException] = []
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"player-{name}",
                                        args=(endpoint, session, seed, rate, connect_timeout, delay_s))
        self._thread.start()
        if wait and not self.ready.wait(timeout):
            self.close()
            raise AssertionError(f"player {name} did not appear within {timeout:.0f} s")
        if self.errors:
            self.close()

    def _run(self, endpoint, session, seed, rate, connect_timeout, delay_s) -> None:
        from bench.impair import publish
        from protocol.codec import encode_profile
        from protocol.keys import online_key, profile_key
        from services.zenoh_bus import ZenohBus, zenoh_config

        try:
            with ZenohBus.open(zenoh_config(connect=[endpoint], connect_timeout=connect_timeout)) as bus:
                self.opened.set()
                if self.stop.wait(delay_s):
                    return
                bus.serve(profile_key(session, self.name), encode_profile(self.profile))
                bus.declare_token(online_key(session, self.name))
                self.bus = bus
                self.ready.set()
                if rate is not None:
                    publish(bus, self.key, self.profile.ranges, np.random.default_rng(seed), 10**9, rate,
                            stop=self.stop)
                self.stop.wait()
        except BaseException as exc:  # raised again by close
            self.errors.append(exc)
            self.ready.set()

    def close(self) -> None:
        """Stop sending, close the session (its token goes) and raise what went wrong in the thread."""
        self.stop.set()
        self._thread.join(20)
        assert not self._thread.is_alive(), f"player {self.name} did not stop"
        if self.errors:
            raise AssertionError(f"player {self.name} failed: {self.errors[0]!r}") from self.errors[0]


@pytest.fixture
def player():
    """Start player stand-ins: ``player(endpoint, session, name, n_aus, **options)`` -> a started
    PlayerStandIn; each one is closed (and its failures raised) at the end of the test."""
    started: list[PlayerStandIn] = []

    def start(*args, **kwargs) -> PlayerStandIn:
        p = PlayerStandIn(*args, **kwargs)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.close()


# The small studio-trained AAM, its kernel tables and the 25-degree three-camera rig the fit and
# localiser tests share (one of each per test module, as when each module built its own).
@pytest.fixture(scope="module")
def model():
    from facecast.aam.model import build_from_samples
    from facecast.testing.synthetic_faces import synthetic_samples

    return build_from_samples(synthetic_samples(np.random.default_rng(0), 30, 128), frame=64)


@pytest.fixture(scope="module")
def tables(model):
    from facecast.fit.objective import KernelTables

    return KernelTables.from_model(model)


@pytest.fixture(scope="module")
def rig():
    """left, centre, right; left + right are the stereo pair."""
    from facecast.studio.rig import make_rig

    return make_rig(3, angle_deg=25.0)


@dataclass(frozen=True)
class GamerFrame:
    """One neutral frame of the small enrolment's gamer through its own rig: the gamer model and its
    kernel tables, the capture, its grey images and its cameras."""

    model: object
    tables: object
    capture: object
    images: list
    cameras: list


@pytest.fixture
def gamer_frame(small_enrolment) -> GamerFrame:
    from enroll.gamer import gray, synthetic_capture
    from facecast.fit.objective import KernelTables

    model = small_enrolment.profile.gamer_model
    head, style = small_enrolment.gamer
    cap = synthetic_capture(head, np.zeros(len(style.scale)), small_enrolment.enrolment.captures[0].cameras,
                            np.random.default_rng(3))
    return GamerFrame(model, KernelTables.from_model(model), cap, [gray(i) for i in cap.images],
                      list(cap.cameras))
