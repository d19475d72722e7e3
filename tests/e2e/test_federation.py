"""A session spanning several ``facecast router`` processes joined with ``--connect``: players on
the first router, the renderer on the last; each router enforces its own access control, and the
stream survives a restart of the router in the middle of the chain."""

import json
import threading
import time

import numpy as np
import pytest
from e2e_helpers import wait_for

from bench.impair import publish
from bench.stream import bench_profile, studio_avatar
from facecast.errors import NetworkError
from facecast.net import free_port
from facecast.testing.processes import start_router
from protocol import frame_key, online_key, pattern, profile_key
from protocol.codec import encode_profile
from services.access import EGRESS_MESSAGES, PLAYER_MESSAGES, RENDERER_MESSAGES, write_secure_config
from services.renderer.grid import GridDrawer
from services.renderer.playout import PlayoutConfig
from services.renderer.service import RendererConfig, RendererService
from services.zenoh_bus import ZenohBus, zenoh_config

pytestmark = pytest.mark.e2e

SESSION = "fed"
UPSTREAM_ZID = "a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1a1"  # router A's zenoh id, named in router B's rules


def loopback():
    return f"tcp/127.0.0.1:{free_port()}"


def renderer(bus, avatar):
    return RendererService(bus, RendererConfig(session=SESSION, playout=PlayoutConfig(delay=0.0)),
                           {"cartoon": avatar}, GridDrawer(64, 48))


def drawn_until(service, player, predicate, timeout=60.0):
    """Step ``service`` until ``predicate`` holds for the list of ``player``'s Drawn; -> that list."""
    drawn = []

    def done():
        drawn.extend(d for d in service.step() if d.player == player)
        return predicate(drawn)

    assert wait_for(done, timeout, step=0.01), (len(drawn), service.stats())
    return drawn


def test_three_routers_in_a_chain_and_the_middle_one_restarts(player):
    avatar = studio_avatar()
    a, m, b = loopback(), loopback(), loopback()
    first = start_router(a)
    middle = start_router(m, "--connect", a, "--no-multicast-scouting")
    last = start_router(b, "--connect", m)
    try:
        alice = player(a, SESSION, "alice", avatar.vertex_map.n_params, rate=25.0)
        with ZenohBus.open(zenoh_config(connect=[b])) as bus:
            service = renderer(bus, avatar)
            try:
                before = drawn_until(service, "alice", lambda d: len({x.seq for x in d}) >= 10)
                assert service.players["alice"].profile == alice.profile  # fetched through 3 routers
                assert middle.stop() == 0, middle.tail()
                middle = start_router(m, "--connect", a)
                newest = max(d.seq for d in before)
                # the stream comes back through the new middle router: fresh frames are drawn
                after = drawn_until(service, "alice",
                                    lambda d: len({x.seq for x in d if x.seq > newest + 25}) >= 10)
                assert "alice" in service.players and after
            finally:
                service.close()
    finally:
        for r in (last, middle, first):
            r.stop()


def _secure_pair(tmp_path):
    """Router A (players) and router B (renderers), B joined to A as A's renderer "relay"."""
    a_end, b_end = loopback(), loopback()
    setup_a = write_secure_config(tmp_path / "a", SESSION, ["alice"], ["relay"], listen=a_end, tls=False)
    setup_b = write_secure_config(tmp_path / "b", SESSION, ["carol"], ["view", "view2"], listen=b_end,
                                  tls=False)
    conf_a = json.loads(setup_a.router_config.read_text())
    conf_a["id"] = UPSTREAM_ZID
    setup_a.router_config.write_text(json.dumps(conf_a))
    conf_b = json.loads(setup_b.router_config.read_text())
    conf_b["connect"] = {"endpoints": [a_end]}
    conf_b["transport"]["auth"]["usrpwd"].update(user="relay", password=setup_a.passwords["relay"])
    acl = conf_b["access_control"]
    prefix = f"facecast/{SESSION}/**"
    acl["rules"] += [
        {"id": "from-upstream", "messages": list(PLAYER_MESSAGES), "flows": ["ingress"],
         "permission": "allow", "key_exprs": [prefix]},
        {"id": "to-upstream", "messages": list(RENDERER_MESSAGES), "flows": ["egress"],
         "permission": "allow", "key_exprs": [prefix]}]
    acl["subjects"].append({"id": "upstream", "zids": [UPSTREAM_ZID]})
    acl["policies"].append({"id": "upstream", "rules": ["from-upstream", "to-upstream"],
                            "subjects": ["upstream"]})
    setup_b.router_config.write_text(json.dumps(conf_b))
    assert set(EGRESS_MESSAGES) >= set(PLAYER_MESSAGES)
    return setup_a, setup_b


def test_two_secure_routers_each_enforce_their_own_rules(tmp_path):
    avatar = studio_avatar()
    setup_a, setup_b = _secure_pair(tmp_path)
    router_a = start_router(None, "--config", str(setup_a.router_config))
    router_b = start_router(None, "--config", str(setup_b.router_config))
    rng = np.random.default_rng(0)
    profile = bench_profile("alice", avatar.vertex_map.n_params, rng)
    try:
        with ZenohBus.open(setup_a.client("alice")) as alice, \
                ZenohBus.open(setup_b.client("view")) as view, \
                ZenohBus.open(setup_b.client("view2")) as watcher, \
                ZenohBus.open(setup_b.client("carol")) as carol, \
                ZenohBus.open(setup_a.client("relay")) as upstream:
            alice.serve(profile_key(SESSION, "alice"), encode_profile(profile))
            alice.declare_token(online_key(SESSION, "alice"))
            service = renderer(view, avatar)
            spy = watcher.subscribe(pattern(SESSION, "frame"))  # another session: no local delivery
            spy_a = upstream.subscribe(pattern(SESSION, "frame"))  # a renderer of router A
            stop = threading.Event()
            sender = threading.Thread(target=publish, args=(alice, frame_key(SESSION, "alice"),
                                                            profile.ranges, rng, 10**9, 25.0),
                                      kwargs={"stop": stop}, daemon=True)
            sender.start()
            try:
                # A admits alice, B admits view, the A-B link carries the session both ways
                drawn_until(service, "alice", lambda d: len({x.seq for x in d}) >= 5)
                # B's rules: carol (a player of B) may not publish as alice, view may not publish at all
                put_at = time.time()
                for _ in range(50):
                    carol.put(frame_key(SESSION, "alice"), b"forged-by-carol")
                    view.put(frame_key(SESSION, "alice"), b"forged-by-view")
                    carol.put(frame_key(SESSION, "carol"), b"carol-own")

                def own_arrived():
                    return any(m.payload == b"carol-own" for m in (got.extend(spy.drain()) or got))

                got = []
                assert wait_for(own_arrived, 20), "carol's own frames never reached view"
                forged = [m for m in got if m.payload.startswith(b"forged")]
                assert forged == []
                # A's rules: B joined A as a renderer, so nothing B's clients put reaches A's clients;
                # alice's frames sent after carol's puts arrive there, carol's never do
                seen_a = []
                assert wait_for(lambda: (seen_a.extend(spy_a.drain()),
                                         sum(m.received > put_at for m in seen_a) >= 10)[1], 20)
                assert {m.key for m in seen_a} == {frame_key(SESSION, "alice")}
                assert not any(m.payload.startswith(b"forged") for m in seen_a)
                assert service.stats()["rejected"] == {}
            finally:
                stop.set()
                sender.join(10)
                service.close()
        with pytest.raises(NetworkError), ZenohBus.open(
                zenoh_config(connect=[setup_b.endpoint], connect_timeout=2.0)):
            pass  # unauthenticated clients are refused by B
    finally:
        for r in (router_b, router_a):
            r.stop()
