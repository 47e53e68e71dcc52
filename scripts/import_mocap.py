"""Converts CMU motion capture (the paper's data) to ttl_drake clips and bodies.

Usage (each source optional; they are fetched repositories, never part of this one)::

    python scripts/import_mocap.py --out runs/mocap \\
        --cmu-asfamc <github:cyun9601/CMU-MOCAP-Data checkout> \\
        --acrnn <github:papagina/Auto_Conditioned_RNN_motion checkout> \\
        --jump <github:arpspoof/Jump checkout> \\
        --cmu-bvh-headers <folder of CMU BVH headers, <subject>.bvh> \\
        [--bodies models/bodies/bodies.json] [--ship cmu02_01 ...]

Writes ``<out>/<clip>.npz`` (the ``models/motions`` layout plus ``subject`` and ``licence``),
``<out>/index.json`` (one row per clip: source file, CMU subject, frames, fps, licence) and the
bodies file (every skeleton's ``TREE`` bone lengths, ``ttl_drake.motion.bodies``). ``--ship``
copies the named clips into ``models/motions`` for the simulator.

Sources
-------
* ``--cmu-asfamc``: ``data/CMU/asfamc/subjects/<s>/<s>.asf`` + ``<s>_<k>.amc`` (120 fps), each
  subject on its own skeleton (``mocap.import_asf_amc``). Clip ``cmu<s>_<k>``.
* ``--acrnn``: ``train_data_bvh/{salsa,indian,martial}/*.bvh`` (CMU data on one Poser skeleton,
  cm; the folder's readme gives the true frame rates, salsa 60 fps although its files say 120).
  Clip ``acrnn_<style>_<k>``; subject "acrnn" (the files do not name the CMU subject).
* ``--jump``: ``data/vae/txt/cmu*/<s>/<s>_<k>.txt``, CMU clips retargeted to the DeepMimic
  humanoid (MIT), converted exactly as ``scripts/import_motions.py`` does (pybullet). Clip
  ``jump<s>_<k>``, on the DeepMimic body (``bodies.repose`` puts them on others).
* ``--cmu-bvh-headers``: HIERARCHY sections of the CMU BVH conversion (one per subject): bodies
  only.

Credit: the data used in this project was obtained from mocap.cs.cmu.edu (free for research, may
be included in products, not to be resold).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

from ttl_drake import skeleton  # noqa: E402
from ttl_drake.motion import bodies, mocap  # noqa: E402
from ttl_drake.motion.clips import MOTIONS_DIR, load_clip  # noqa: E402

CMU_CREDIT = "The data used in this project was obtained from mocap.cs.cmu.edu."
CMU_TERMS = (
    "CMU Graphics Lab Motion Capture Database: free for research, may be included in products, not resold"
)
ACRNN_FPS = {"salsa": 60.0, "indian": 120.0, "martial": 120.0}  # train_data_bvh/readme.txt


def save_clip(out: Path, name: str, clip: mocap.ImportedClip, source: str, subject: str, licence: str):
    np.savez_compressed(
        out / f"{name}.npz",
        positions=clip.positions,
        fps=np.float64(clip.fps),
        joint_names=np.array(skeleton.JOINT_NAMES),
        rest_positions=clip.rest,
        stature=np.float64(clip.stature),
        sole_below_ankle=np.float64(mocap.SOLE_BELOW_ANKLE * clip.stature),
        loop=np.array("none"),
        loop_closed=np.bool_(False),
        source=np.array(source),
        subject=np.array(subject),
        licence=np.array(licence),
    )
    return {
        "clip": name,
        "subject": subject,
        "source": source,
        "frames": int(clip.positions.shape[0]),
        "fps": clip.fps,
        "source_fps": round(clip.source_fps, 3),
        "stature_m": round(clip.stature, 4),
        "max_bone_change_mm": round(
            float(1000 * np.abs(bodies.tree_lengths(clip.positions) - bodies.tree_lengths(clip.rest)).max()),
            3,
        ),
        "licence": licence,
    }


def import_cmu_asfamc(root: Path, out: Path, body_rows: list) -> list:
    rows = []
    subjects = sorted((root / "data" / "CMU" / "asfamc" / "subjects").iterdir())
    files = [(s, amc) for s in subjects for amc in sorted(s.glob("*.amc"))]
    first = {s: min(s.glob("*.amc")) for s in subjects}  # each subject's body from its first clip
    for s, amc in tqdm(files, desc="CMU ASF/AMC"):
        asf = s / f"{s.name}.asf"
        clip = mocap.import_asf_amc(asf, amc)
        name = f"cmu{amc.stem}"
        src = f"github:cyun9601/CMU-MOCAP-Data {amc.relative_to(root)} ({asf.name})"
        rows.append(save_clip(out, name, clip, src, s.name.zfill(2), CMU_TERMS))
        if amc == first[s]:
            body_rows.append(
                (f"cmu{s.name.zfill(2)}", clip.rest, f"CMU subject {s.name}: {asf.relative_to(root)}")
            )
    return rows


def import_acrnn(root: Path, out: Path) -> list:
    rows = []
    files = sorted((root / "train_data_bvh").glob("*/*.bvh"))
    for path in tqdm(files, desc="acRNN BVH"):
        style = path.parent.name
        clip = mocap.import_bvh(path, mocap.ACRNN_BVH_MAP, 0.01, fps=ACRNN_FPS[style])
        name = f"acrnn_{style}_{path.stem}"
        src = f"github:papagina/Auto_Conditioned_RNN_motion {path.relative_to(root)} (CMU data, MIT repo)"
        rows.append(save_clip(out, name, clip, src, "acrnn", CMU_TERMS + "; repository MIT"))
    return rows


def import_jump(root: Path, out: Path) -> list:
    sys.path.insert(0, str(REPO_ROOT / "scripts"))
    import import_motions

    rows = []
    fk = import_motions.HumanoidFK()
    rest = import_motions.rest_pose(fk)
    try:
        files = sorted((root / "data" / "vae" / "txt").glob("cmu*/*/*.txt"))
        for path in tqdm(files, desc="Jump (DeepMimic)"):
            c = import_motions.convert_clip(fk, path, close=False)
            positions = mocap.resample(c["positions"], c["fps"], mocap.TARGET_FPS)
            clip = mocap.ImportedClip(positions, rest, float(rest[0, 2]), mocap.TARGET_FPS, c["fps"])
            subject = path.parent.name.zfill(2)
            name = f"jump{path.stem}"
            src = f"github:arpspoof/Jump {path.relative_to(root)} (CMU retargeted to the DeepMimic humanoid)"
            rows.append(save_clip(out, name, clip, src, subject, CMU_TERMS + "; repository MIT"))
    finally:
        fk.close()
    return rows


def header_bodies(folder: Path, body_rows: list) -> None:
    """Bodies of the CMU BVH headers; their unit is found from the subjects also in ASF form."""
    for path in sorted(folder.glob("*.bvh")):
        text = path.read_text()
        rest = mocap.rest_joints_of_bvh_header(text, mocap.CMU_BVH_MAP, 1.0, str(path))
        body_rows.append(
            (f"cmubvh{path.stem}", rest, f"CMU subject {int(path.stem)}: BVH header {path.name}")
        )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=REPO_ROOT / "runs" / "mocap")
    parser.add_argument("--cmu-asfamc", type=Path)
    parser.add_argument("--acrnn", type=Path)
    parser.add_argument("--jump", type=Path)
    parser.add_argument("--cmu-bvh-headers", type=Path)
    parser.add_argument("--bodies", type=Path, default=bodies.BODIES_FILE)
    parser.add_argument("--ship", nargs="*", default=[], help="clips to copy into models/motions")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, body_rows = [], []
    if args.cmu_asfamc:
        rows += import_cmu_asfamc(args.cmu_asfamc, args.out, body_rows)
    if args.acrnn:
        rows += import_acrnn(args.acrnn, args.out)
    if args.jump:
        rows += import_jump(args.jump, args.out)
    index = args.out / "index.json"
    old = {r["clip"]: r for r in json.loads(index.read_text())["clips"]} if index.is_file() else {}
    old.update({r["clip"]: r for r in rows})
    index.write_text(
        json.dumps({"credit": CMU_CREDIT, "clips": sorted(old.values(), key=lambda r: r["clip"])}, indent=1)
    )
    print(f"{len(rows)} clips -> {args.out} ({len(old)} in the index)")

    # Bodies: the DeepMimic body, each ASF subject, each BVH header (unit fitted on shared subjects).
    template = load_clip("walk").rest_positions
    dm = bodies.body_from_rest("deepmimic", template, "DeepMimic humanoid (pybullet 3.2.7)")
    if args.cmu_bvh_headers:
        asf = {name: r for name, r, _ in body_rows}
        header_rows: list = []
        header_bodies(args.cmu_bvh_headers, header_rows)
        # The BVH conversion has the ASF's unit (0.45 in) but merges the thorax into the neck,
        # so its spine is ~0.12 m short: every bone is calibrated by the median ratio of its
        # ASF to its BVH length over the subjects present in both forms.
        shared = [
            (asf[f"cmu{n[-2:]}"], r) for n, r, _ in header_rows if f"cmu{n[-2:]}" in asf and n[-3] == "0"
        ]
        if shared:
            ratio = np.median([bodies.tree_lengths(a) / bodies.tree_lengths(r) for a, r in shared], axis=0)
        else:
            ratio = np.full(len(bodies.TREE), mocap.INCH / 0.45)
        print(f"CMU BVH bone calibration ({len(shared)} shared subjects), m per unit:")
        print("  " + ", ".join(f"{n} {v:.4f}" for n, v in zip(bodies.TREE_NAMES, ratio, strict=True)))
        body_rows += [(n, r, s) for n, r, s in header_rows]
        calibration = {n: ratio for n, _, _ in header_rows}
    else:
        calibration = {}
    out_bodies = [dm]
    for name, rest, source in body_rows:
        lengths = bodies.tree_lengths(rest) * calibration.get(name, 1.0)
        out_bodies.append(bodies.Body(name, lengths, bodies.upright_stature(lengths), source))
    # A skeleton whose proportions are far off everyone else's is a conversion or transcription
    # fault, not a person: any bone more than 30 % from the median share of the stature.
    shares = np.array([b.lengths / b.stature for b in out_bodies])
    median = np.median(shares, axis=0)
    keep = np.all(np.abs(shares / median - 1) < 0.30, axis=1)
    for b, k in zip(out_bodies, keep, strict=True):
        if not k:
            worst = int(np.argmax(np.abs(b.lengths / b.stature / median - 1)))
            print(
                f"dropped body {b.name}: {bodies.TREE_NAMES[worst]} "
                f"{b.lengths[worst] / b.stature / median[worst]:.2f}x the median"
            )
    out_bodies = [b for b, k in zip(out_bodies, keep, strict=True) if k]
    if body_rows:
        args.bodies.parent.mkdir(parents=True, exist_ok=True)
        data = {
            "credit": CMU_CREDIT,
            "bones": list(bodies.TREE_NAMES),
            "note": "lengths [m] of ttl_drake.motion.bodies.TREE; stature = crown height standing "
            "upright (bodies.upright_stature); made by scripts/import_mocap.py",
            "bodies": [
                {
                    "name": b.name,
                    "stature": round(b.stature, 4),
                    "lengths": [round(v, 4) for v in b.lengths],
                    "source": b.source,
                }
                for b in out_bodies
            ],
        }
        args.bodies.write_text(json.dumps(data, indent=1))
        s = np.array([b.stature for b in out_bodies])
        print(
            f"{len(out_bodies)} bodies -> {args.bodies}: "
            f"statures {s.min():.2f}-{s.max():.2f} m, median {np.median(s):.2f}"
        )
    for name in args.ship:
        shutil.copy(args.out / f"{name}.npz", MOTIONS_DIR / f"{name}.npz")
        print(f"shipped {name} -> {MOTIONS_DIR}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
