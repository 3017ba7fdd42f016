"""Place recognition by bag of binary words: its cost per keyframe, and how often it is right.

A session-like database: ``--keyframes`` ORB pictures of warped views of the TEST textures
(textures the vocabulary never saw), many views per texture, so neighbouring keyframes
overlap as a walk's do, and 8 views of each real picture in ``../shared/data`` where present
(a corridor walk's JPEGs, Kinect and EuRoC frames: what a real room gives ORB). ``--queries``
revisits of test textures (each a small camera move from a stored view) are then looked up;
each row times the vocabulary's ``transform`` of a keyframe's descriptors and the database
``query``, per keyframe (median, p95), and scores the answer: recall@1 is the share of
revisits whose best match shows the place (a stored view whose centre the revisit sees),
texture@1 the share whose best match shows the same texture; real recall@1 is recall@1 of
one revisit per two real keyframes. Plain (featureless) textures are in the database as
distractors but are never queried. Revisits are transformed as keyframes are (a session
with growing words learns from them), but not added to the database.

Rows: the shipped vocabulary without and with growing words (the session default), any
``--vocab`` files, and the training time of the default vocabulary (``--no-train`` skips
it: ~1 min).

    python bench/bench_bow.py
    python bench/bench_bow.py --vocab /tmp/v10x5.npz --no-train

Writes ``bench/results/bow[-NAME].json`` (``--name``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.loop.database import BowDatabase
from iloco.loop.train import VIEW_SIZE, texture_grey, train_default, view_homography, warp_view
from iloco.loop.vocabulary import DEFAULT_GROW_DISTANCE, Vocabulary, default_vocabulary
from iloco.odometry.features import OrbExtractor
from iloco.odometry.settings import RgbdVoConfig
from iloco.sim.textures import TEST_TEXTURES, is_plain

ROOT = Path(__file__).resolve().parents[1]


def revisit(rng: np.random.Generator) -> np.ndarray:
    """A small camera move in the picture: shift, roll, zoom and a little perspective."""
    w, h = VIEW_SIZE
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    c = corners.mean(axis=0)
    a = np.deg2rad(rng.uniform(-12, 12))
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) * rng.uniform(0.85, 1.15)
    moved = (corners - c) @ R.T + c + rng.uniform(-0.12, 0.12, 2) * [w, h]
    moved += rng.uniform(-0.04, 0.04, (4, 2)) * w
    return cv2.getPerspectiveTransform(corners.astype(np.float32), moved.astype(np.float32))


def picture(grey: np.ndarray, H: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A camera's picture through ``H``: gain, offset and sensor noise on the warp."""
    view = warp_view(grey, H).astype(np.float32) * rng.uniform(0.8, 1.2) + rng.uniform(-10, 10)
    view += rng.normal(0.0, 1.5, view.shape).astype(np.float32)
    return np.clip(np.round(view), 0, 255).astype(np.uint8)


def real_pictures() -> dict[str, np.ndarray]:
    """Grey pictures (640 wide) of the real recordings in ``../shared/data``, where present:
    a corridor walk's JPEGs, a Kinect's colour frames, a few EuRoC frames."""
    root = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))
    files = sorted((root / "iphone-3dscanner-head").glob("frame_*.jpg"))
    files += sorted((root / "kinect-rgbd-5" / "color").glob("*.png"))
    files += sorted((root / "euroc-v1_01-micro" / "mav0" / "cam0" / "data").glob("*.png"))[::30]
    out = {}
    for f in files:
        grey = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        h, w = grey.shape
        size = (640, int(round(h * 640 / w)))
        out[f"{f.parent.name}/{f.name}"] = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
    return out


def session(
    keyframes: int, queries: int, seed: int = 0, real: bool = True, real_step: int = 2
) -> dict:
    """Descriptors of the stored keyframes and of the revisits, with what each shows.

    With ``real``, each real picture adds 8 keyframes, and every ``real_step``-th of those
    a revisit (scored apart: ``real_recall_at_1``)."""
    extractor = OrbExtractor(RgbdVoConfig().orb)
    greys = {n: texture_grey(n) for n in TEST_TEXTURES}
    per = {n: 0 for n in greys}
    # Featureless walls get a few keyframes, textured ones share the rest.
    plain = [n for n in greys if is_plain(n)]
    textured = [n for n in greys if not is_plain(n)]
    for n in plain:
        per[n] = max(1, keyframes // (10 * len(plain)))
    left = keyframes - sum(per.values())
    for i, n in enumerate(textured):
        per[n] = left // len(textured) + (i < left % len(textured))
    photos = real_pictures() if real else {}
    greys.update(photos)
    per.update({n: 8 for n in photos})
    # The real pictures' keyframes are part of the total.
    for i, n in enumerate(textured):
        per[n] -= 8 * len(photos) // len(textured) + (i < 8 * len(photos) % len(textured))
    db = {"descriptors": [], "texture": [], "H": []}
    for n, grey in greys.items():
        for v in range(per[n]):
            rng = np.random.default_rng([seed, zlib.crc32(n.encode()), v])
            H = view_homography(grey.shape[:2], rng, scale=(0.4, 0.9), max_roll_deg=25)
            db["descriptors"].append(extractor.detect(picture(grey, H, rng)).descriptors)
            db["texture"].append(n)
            db["H"].append(H)
    rng = np.random.default_rng([seed, 1])
    test = [i for i, n in enumerate(db["texture"]) if n in textured]
    sources = {"test": rng.choice(test, size=queries, replace=False).tolist()}
    sources["real"] = [i for i, n in enumerate(db["texture"]) if n in photos][::real_step]
    out = {"db": db}
    for kind, chosen in sources.items():
        q = {"descriptors": [], "texture": [], "H": [], "source": []}
        for i in chosen:
            n = db["texture"][i]
            H = revisit(rng) @ db["H"][i]
            q["descriptors"].append(extractor.detect(picture(greys[n], H, rng)).descriptors)
            q["texture"].append(n)
            q["H"].append(H)
            q["source"].append(i)
        out[kind] = q
    return out


def shows_place(db: dict, q: dict, qi: int, entry: int) -> bool:
    """Whether the stored view ``entry``'s centre falls inside revisit ``qi``'s picture."""
    if db["texture"][entry] != q["texture"][qi]:
        return False
    w, h = VIEW_SIZE
    centre = np.array([[[w / 2, h / 2]]], np.float64)
    in_texture = cv2.perspectiveTransform(centre, np.linalg.inv(db["H"][entry]))
    u, v = cv2.perspectiveTransform(in_texture, q["H"][qi])[0, 0]
    return bool(0 <= u < w and 0 <= v < h)


def run_row(label: str, data: dict, vocab: Vocabulary, grow: int | None) -> dict:
    """Build the database, then time and score every revisit (the test ones timed)."""
    db = data["db"]
    lookup = vocab.session(grow) if grow is not None else None

    def transform(d: np.ndarray):
        return lookup.transform(d) if lookup is not None else vocab.transform(d)

    database = BowDatabase()
    t0 = time.perf_counter()
    for i, d in enumerate(db["descriptors"]):
        database.add(i, transform(d))
    row = {
        "label": label,
        "vocabulary": vocab.id,
        "words": vocab.n_words,
        "grow_distance": grow,
        "keyframes": len(database),
        "build_s": time.perf_counter() - t0,
    }
    for kind in ("test", "real"):
        q = data[kind]
        transform_ms, query_ms, total_ms = [], [], []
        hits = texture_hits = 0
        for qi, d in enumerate(q["descriptors"]):
            t0 = time.perf_counter()
            bow = transform(d)
            t1 = time.perf_counter()
            matches = database.query(bow, max_results=10)
            t2 = time.perf_counter()
            transform_ms.append(1e3 * (t1 - t0))
            query_ms.append(1e3 * (t2 - t1))
            total_ms.append(1e3 * (t2 - t0))
            if matches:
                hits += shows_place(db, q, qi, matches[0].entry)
                texture_hits += db["texture"][matches[0].entry] == q["texture"][qi]
        n = max(len(q["descriptors"]), 1)
        if kind == "test":
            row.update(
                queries=len(q["descriptors"]),
                transform_median_ms=float(np.median(transform_ms)),
                query_median_ms=float(np.median(query_ms)),
                total_median_ms=float(np.median(total_ms)),
                total_p95_ms=float(np.percentile(total_ms, 95)),
                recall_at_1=hits / n,
                texture_at_1=texture_hits / n,
            )
        else:
            row.update(real_queries=len(q["descriptors"]), real_recall_at_1=hits / n)
    row["grown_words"] = lookup.n_new_words if lookup is not None else 0
    row["grown_mb"] = lookup.nbytes / 1e6 if lookup is not None else 0.0
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--keyframes", type=int, default=1000)
    p.add_argument("--queries", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vocab", action="append", default=[], help="another vocabulary file")
    p.add_argument("--no-train", action="store_true", help="skip timing the training")
    p.add_argument("--name", default=None)
    args = p.parse_args()
    console = Console(width=150)
    t0 = time.perf_counter()
    data = session(args.keyframes, args.queries, args.seed)
    console.print(f"ORB of {args.keyframes} keyframes + {args.queries} revisits: "
                  f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
    vocabs = [("shipped", default_vocabulary())]
    vocabs += [(Path(v).name, Vocabulary.load(v)) for v in args.vocab]
    rows = []
    for label, vocab in vocabs:
        # Warm the compiled kernels (a few keyframes) so that no row pays for loading them.
        small = {"db": {k: v[:20] for k, v in data["db"].items()}}
        small.update({kind: {k: v[:2] for k, v in data[kind].items()} for kind in ("test", "real")})
        for grow in (None, DEFAULT_GROW_DISTANCE):
            run_row(label, small, vocab, grow)
        for grow in (None, DEFAULT_GROW_DISTANCE):
            name = f"{label}, grow {grow}" if grow is not None else f"{label}"
            rows.append(run_row(name, data, vocab, grow))
            console.print(rows[-1])
    table = Table(title=f"bag of words: {args.keyframes} keyframes, {args.queries} revisits")
    for col in (
        "vocabulary", "words", "grown", "MB", "transform ms", "query ms", "total ms", "p95",
        "recall@1", "texture@1", "real recall@1",
    ):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(
            r["label"],
            str(r["words"]),
            str(r["grown_words"]),
            f"{r['grown_mb']:.0f}",
            f"{r['transform_median_ms']:.2f}",
            f"{r['query_median_ms']:.2f}",
            f"{r['total_median_ms']:.2f}",
            f"{r['total_p95_ms']:.2f}",
            f"{r['recall_at_1']:.3f}",
            f"{r['texture_at_1']:.3f}",
            f"{r['real_recall_at_1']:.3f}",
        )
    console.print(table)
    training = None
    if not args.no_train:
        _, training = train_default(seed=0)
        console.print(
            f"training the default vocabulary: {training['time_s']:.1f} s "
            f"(ORB {training['features_s']:.1f} s, tree {training['tree_s']:.1f} s), "
            f"{training['images']} pictures, {training['descriptors']} descriptors, "
            f"{training['words']} words, id {training['id']}"
        )
    name = "bow" + (f"-{args.name}" if args.name else "")
    path = ROOT / "bench" / "results" / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_1min": os.getloadavg()[0],
    }
    path.write_text(json.dumps({"meta": meta, "rows": rows, "training": training}, indent=1))
    console.print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
