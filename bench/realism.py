"""Photo-real studio gamers as a stranger sees them: the real-face localiser on their renders.

Each head (photo-real gamers and, for comparison, plain studio heads) is rendered through the studio
rig's centre camera at yaw 0, +-15, +-30, +-45 degrees, a few seeded scenes (light, backdrop, sensor
noise) and small expressions per yaw. Per yaw: the hit rate (the localiser found a face whose box holds
the true landmarks' centre) and the NME of that face's 68 points against the exact ground truth
(median and worst over the hits). Prints and writes JSON; nothing is asserted.

``facecast bench realism --photo FACE.jpg [--pts FACE.pts] [--gamer DIR] [--json out.json]``
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

from bench import emit
from facecast import metrics

YAWS = (0.0, -15.0, 15.0, -30.0, 30.0, -45.0, 45.0)


@dataclass(frozen=True)
class RealismOptions:
    """yaws: degrees; scenes: renders per yaw and head; plain: plain studio heads for comparison;
    backend: the facecast.locate backend; seed: scenes, expressions and plain identities;
    width, height: the centre camera's image size."""

    yaws: tuple[float, ...] = YAWS
    scenes: int = 4
    plain: int = 3
    backend: str = "auto"
    seed: int = 0
    width: int = 320
    height: int = 240


def score_head(head, localiser, o: RealismOptions, rng: np.random.Generator) -> dict:
    """The localiser on one head's renders -> {"by_yaw": {yaw: figures}, "frontal": ..., "all": ...}."""
    from facecast.studio.datasets import head_pivot, pose_about_pivot
    from facecast.studio.expressions import N_TRAJECTORY_AUS
    from facecast.studio.rig import make_rig
    from facecast.studio.scene import render_view, sample_scene

    cam = make_rig(3, 25.0, 0.7, o.width, o.height, None).cameras[1]
    pivot = head_pivot(head.landmarks(np.zeros(head.n_aus)))
    rows: dict[float, list[tuple[bool, float]]] = {}
    for yaw in o.yaws:
        for _ in range(o.scenes):
            scene = sample_scene(rng, "random")
            w = np.zeros(head.n_aus)
            k = rng.choice(N_TRAJECTORY_AUS, size=2, replace=False)
            w[k] = rng.uniform(0.0, 0.4, 2)
            pitch, roll = np.radians(rng.normal(0.0, 3.0, 2))
            R, t = pose_about_pivot(pivot, pitch, np.radians(yaw), roll)
            view = render_view(head, w, R, t, cam, scene, rng)
            truth = np.asarray(view.landmarks2d, dtype=np.float64)
            c = truth.mean(axis=0)
            faces = [f for f in localiser.locate(view.image)
                     if f.box[0] <= c[0] <= f.box[2] and f.box[1] <= c[1] <= f.box[3]]
            if faces:
                face = max(faces, key=lambda f: f.area)
                rows.setdefault(yaw, []).append((True, float(metrics.nme(face.points, truth))))
            else:
                rows.setdefault(yaw, []).append((False, float("inf")))

    def summary(rs: list[tuple[bool, float]]) -> dict:
        hits = [e for h, e in rs if h]
        return {"renders": len(rs), "hit_rate": len(hits) / max(len(rs), 1),
                "nme_median": float(np.median(hits)) if hits else None,
                "nme_worst": float(np.max(hits)) if hits else None}

    every = [r for rs in rows.values() for r in rs]
    return {"by_yaw": {f"{y:+.0f}": summary(rs) for y, rs in rows.items()},
            "frontal": summary(rows.get(0.0, [])), "all": summary(every)}


def run_realism(gamers: list, o: RealismOptions = RealismOptions()) -> dict:
    """gamers: [(name, HeadModel)] photo-real heads -> JSON figures; the plain heads' go under "studio"."""
    from facecast.locate import get_localiser, resolve
    from facecast.studio.head import make_head, sample_identity

    localiser = get_localiser(o.backend)
    out: dict = {"backend": resolve(o.backend), "options": {"yaws": list(o.yaws), "scenes": o.scenes,
                                                            "plain": o.plain, "seed": o.seed,
                                                            "size": [o.width, o.height]},
                 "photo": {}}
    for name, head in gamers:
        out["photo"][name] = score_head(head, localiser, o, np.random.default_rng([o.seed, 1]))
    plain = []
    for i in range(o.plain):
        head = make_head(sample_identity(np.random.default_rng([o.seed, 2, i])))
        plain.append(score_head(head, localiser, o, np.random.default_rng([o.seed, 1])))
    out["studio"] = _pool(plain)
    return out


def _pool(results: list[dict]) -> dict:
    """Several heads' figures as one: renders summed, hit rates averaged by render, NME medians' median."""
    if not results:
        return {}

    def pool(items: list[dict]) -> dict:
        n = sum(i["renders"] for i in items)
        med = [i["nme_median"] for i in items if i["nme_median"] is not None]
        worst = [i["nme_worst"] for i in items if i["nme_worst"] is not None]
        return {"renders": n, "hit_rate": sum(i["hit_rate"] * i["renders"] for i in items) / max(n, 1),
                "nme_median": float(np.median(med)) if med else None,
                "nme_worst": float(np.max(worst)) if worst else None}

    return {"heads": len(results),
            "by_yaw": {y: pool([r["by_yaw"][y] for r in results]) for y in results[0]["by_yaw"]},
            "frontal": pool([r["frontal"] for r in results]), "all": pool([r["all"] for r in results])}


def realism(parser: argparse.ArgumentParser):
    parser.add_argument("--photo", action="append", default=[], help="a photograph (repeatable)")
    parser.add_argument("--pts", action="append", default=[],
                        help="its 68 points (.pts), in the order of --photo; omit to locate them")
    parser.add_argument("--gamer", action="append", default=[], help="a gamer folder (repeatable)")
    parser.add_argument("--json", dest="json_path", default=None, help="also write the JSON here")
    parser.add_argument("--scenes", type=int, default=4, help="renders per yaw and head (default 4)")
    parser.add_argument("--plain", type=int, default=3, help="plain studio heads to compare (default 3)")
    parser.add_argument("--backend", default="auto", help="the localiser (default auto)")
    parser.add_argument("--seed", type=int, default=0)

    def run(args) -> int:
        from facecast.studio.photo import gamer_from_photo, load_gamer

        gamers = []
        for k, photo in enumerate(args.photo):
            pts = args.pts[k] if k < len(args.pts) and args.pts[k] not in ("", "-") else None
            g = gamer_from_photo(photo, pts)
            gamers.append((g.head.name, g.head))
        for folder in args.gamer:
            g = load_gamer(folder)
            gamers.append((g.head.name, g.head))
        o = RealismOptions(scenes=args.scenes, plain=args.plain, backend=args.backend, seed=args.seed)
        emit(run_realism(gamers, o), args.json_path)
        return 0

    return run

