"""The MuJoCo wheels an ant run on the GPU machine installs, without what it never loads, so that they fit beside
the committed tree in a device call's 64 MiB.

    python experiments/slim_wheels.py SRC_DIR OUT_DIR

SRC_DIR holds the ant's wheel set (`experiments/gpu_detached.sh` says how to fetch it). OUT_DIR receives
mujoco-mjx without its test meshes, integration tests, `*_test.py` and the vendored MuJoCo Warp (imported inside a
`try`: the GPU image has no Warp), mujoco-core without the simulate viewer, its docs and its bundled plugins (the ant
uses none; `import mujoco` skips a missing plugin folder), and every other wheel as it is. Each slim wheel's RECORD
lists only the files it keeps. Sizes (mujoco 4.2.0): mujoco-mjx 7.7 -> 0.28 MB, mujoco-core 10.0 -> 8.4 MB.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import shutil
import zipfile

DROP = {
    "mujoco_mjx-": (
        "mujoco/mjx/test_data/*",
        "mujoco/mjx/integration_test/*",
        "mujoco/mjx/third_party/*",
        "mujoco/mjx/testspeed.py",
        "*_test.py",
    ),
    "mujoco_core-": ("mujoco/_simulate*", "mujoco/doc/*", "mujoco/plugin/*"),
}


def slim(src: str, dst: str, drop: tuple[str, ...]) -> None:
    tmp = dst + ".tmp"
    with zipfile.ZipFile(src) as zi, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as zo:
        record, kept = None, set()
        for info in zi.infolist():
            if info.filename.endswith(".dist-info/RECORD"):
                record = info
            elif not any(fnmatch.fnmatch(info.filename, p) for p in drop):
                zo.writestr(info, zi.read(info), compress_type=zipfile.ZIP_DEFLATED, compresslevel=9)
                kept.add(info.filename)
        if record is None:
            raise SystemExit(f"{src}: no RECORD")
        lines = zi.read(record).decode().splitlines()
        kept.add(record.filename)
        zo.writestr(record, "".join(line + "\n" for line in lines if line.split(",")[0] in kept))
    os.replace(tmp, dst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src")
    ap.add_argument("out")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    for name in sorted(os.listdir(a.src)):
        if not name.endswith(".whl"):
            continue
        src, dst = os.path.join(a.src, name), os.path.join(a.out, name)
        drop = next((d for prefix, d in DROP.items() if name.startswith(prefix)), None)
        slim(src, dst, drop) if drop else shutil.copyfile(src, dst)
        print(f"{name}: {os.path.getsize(src) / 1e6:.2f} -> {os.path.getsize(dst) / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
