"""``companion data fetch``: download the public originals of the real recordings and cut the subsets we use.

Three public sources give the three dataset folders that :mod:`companion.analysis.data.paths` looks for:

- ``euroc_v1_01``: the EuRoC MAV "Vicon Room 1 01 easy" sequence in ASL format (one zip from ETH's dataset
  server, about 1.3 GB): the IMU stream whole, the ground-truth estimate at 20 Hz (every 10th row), the sensor
  files, and the first 40 frames of ``cam0`` (the standstill window, the degenerate-baseline check);
- ``rtk_drive``: the rtklibexplorer/GNSS_IMU car drive (``data/drive_0708``), verbatim, at a pinned commit;
- ``mavlink``: the dronekit-la-testdata ArduCopter log and ArduPilot/UAVLogViewer's VTOL simulator tlog.

Every file written is checked against the SHA-256 it must have (the team's copy), so a changed upstream is an
error that says which file, never a silently different validation. The originals themselves are not pinned: their
SHA-256 is printed so that a mirror can be checked. ``--mirror URL`` fetches ``URL/<host>/<path>`` instead of each
original (a ``wget -x`` layout), e.g. ``file:///srv/mirror``; it is how the tests exercise this module offline.
Each dataset is built in a temporary folder and renamed into place, so an interrupted fetch leaves nothing half done.
"""

from __future__ import annotations

import csv
import hashlib
import io
import shutil
import sys
import tempfile
import urllib.parse
import urllib.request
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

EUROC_URL = "http://robotics.ethz.ch/~asl-datasets/ijrr_euroc_mav_dataset/vicon_room1/V1_01_easy/V1_01_easy.zip"
GNSS_IMU = "https://raw.githubusercontent.com/rtklibexplorer/GNSS_IMU/c35774d7d98b0b459dabe65e91f0a963d498e140"
DRONEKIT = "https://raw.githubusercontent.com/dronekit/dronekit-la-testdata/c7b97dec13ba6d01deda1db53bacf7454ad8ea5f"
UAVLOGVIEWER = "https://raw.githubusercontent.com/ArduPilot/UAVLogViewer/aff70ef0c31d67154a94951af57b3cabbe6bd034"

RTK_FILES = ("LICENSE", "data/drive_0708/imu_1934.csv", "data/drive_0708/imu_1934.csv.tag",
             "data/drive_0708/gnss_1934_sf.pos")  # fmt: skip
EUROC_FRAMES = 40  # cam0 frames kept: the standstill at the start of the sequence
EUROC_TRUTH_EVERY = 10  # 200 Hz ground truth -> 20 Hz
EUROC_TRUTH_HEADER = "#time(ns),px,py,pz,qw,qx,qy,qz,vx,vy,vz,bwx,bwy,bwz,bax,bay,baz"
EUROC_LICENSE = (
    "Dataset belongs to ASL/ETHZ: https://projects.asl.ethz.ch/datasets/doku.php?id=kmavvisualinertialdatasets\n"
)

# SHA-256 of every file a fetch writes; a ``*`` pattern is the SHA-256 of the lines "NAME SHA256\n" of the matching
# files sorted by name (the 40 cam0 frames).
SHA256: dict[str, str] = {
    "euroc_v1_01/imu0.csv": "61cfdd1aace3b0176c080302e66fa7ce09ed0b1130c53aeb377b317285eff1f7",
    "euroc_v1_01/truth_20hz.csv": "16543952bf69f3fb886008a26cc21d3c552deca8fa06087f0bc329c09d7fcbe3",
    "euroc_v1_01/body.yaml": "5de15fe635d9387712c39e75d46e51e743d68554ce89bcf9117b2c49f6e8c4a7",
    "euroc_v1_01/cam0_sensor.yaml": "fecc55f074bb95f8656eae13a90ea9d8947e845fd5883094e207b43b4f65f08d",
    "euroc_v1_01/imu0_sensor.yaml": "3248ece5a445e8f1edba6b5da5b7e7228df1f50376e96195b8d974093878cf3c",
    "euroc_v1_01/cam0/index.csv": "338cba901847f8e7b3b3bf92c748801eaa8d55d41ebd499e79431d585b4848ec",
    "euroc_v1_01/cam0/*.png": "26a08d36a16c8ae6b67c5d2cf2d9d40f22e75fcae7cafd6572517cff2fab00da",
    "rtk_drive/LICENSE": "4fe143b9529e592368657e409da9abee3fff8b24287934e0168594502f487b08",
    "rtk_drive/gnss_1934_sf.pos": "618fba5c7193e8eb448faf95c79c0d198233d5f4e5ad8ffec652893911ff7133",
    "rtk_drive/imu_1934.csv": "f1126bf3b36efc4bef2dd2c7d93bb2a0e1b4ce714005cbea00a9218ad0b3b7a9",
    "rtk_drive/imu_1934.csv.tag": "d30d13d5641df367559472b91b48325601a87c986bf2bb6af368684a36b5ec96",
    "mavlink/arducopter_real_log171.bin": "a4a3883fa13f28d55878c041cb4cc14deb3e5335aad6b9091f235c9b4e0d95f0",
    "mavlink/sitl_vtol.tlog": "18c84c91e28115418c46cd35200ecc7197015a0817049bab6093ab38acd6242c",
}


class FetchError(RuntimeError):
    """A download failed or a file is not what it must be; the message names it."""


@dataclass(frozen=True)
class Dataset:
    name: str
    originals: tuple[str, ...]  # URLs
    build: Callable[[list[Path], Path], None]  # (downloaded originals, empty output folder)


def _text(b: bytes) -> bytes:
    """Unix line endings (the ASL files are written on several systems)."""
    return b.replace(b"\r\n", b"\n")


def _build_euroc(src: list[Path], out: Path) -> None:
    with zipfile.ZipFile(src[0]) as z:
        names = set(z.namelist())

        def member(rel: str) -> bytes:
            for n in (f"mav0/{rel}", f"V1_01_easy/mav0/{rel}"):
                if n in names:
                    return z.read(n)
            raise FetchError(f"{src[0].name}: no mav0/{rel} in the archive")

        (out / "imu0.csv").write_bytes(_text(member("imu0/data.csv")))
        (out / "imu0_sensor.yaml").write_bytes(_text(member("imu0/sensor.yaml")))
        (out / "cam0_sensor.yaml").write_bytes(_text(member("cam0/sensor.yaml")))
        (out / "body.yaml").write_bytes(_text(member("body.yaml")))
        rows = [r for r in csv.reader(io.StringIO(member("state_groundtruth_estimate0/data.csv").decode())) if r]
        body = [r for r in rows if not r[0].startswith("#")][::EUROC_TRUTH_EVERY]
        lines = [EUROC_TRUTH_HEADER] + [",".join([r[0].strip()] + [f"{float(v):g}" for v in r[1:]]) for r in body]
        (out / "truth_20hz.csv").write_text("\n".join(lines) + "\n")
        cam = [r for r in csv.reader(io.StringIO(member("cam0/data.csv").decode())) if r]
        header, frames = cam[0], [r for r in cam[1:] if not r[0].startswith("#")][:EUROC_FRAMES]
        (out / "cam0").mkdir()
        index = [",".join(c.strip() for c in header)]
        for stamp, fname in ((r[0].strip(), r[1].strip()) for r in frames):
            (out / "cam0" / fname).write_bytes(member(f"cam0/data/{fname}"))
            index.append(f"{stamp},{fname}")
        (out / "cam0" / "index.csv").write_text("\n".join(index) + "\n")
    (out / "LICENSE.md").write_text(EUROC_LICENSE)


def _build_copy(*names: str) -> Callable[[list[Path], Path], None]:
    def build(src: list[Path], out: Path) -> None:
        for s, n in zip(src, names, strict=True):
            shutil.copyfile(s, out / n)

    return build


DATASETS: dict[str, Dataset] = {
    "euroc_v1_01": Dataset("euroc_v1_01", (EUROC_URL,), _build_euroc),
    "rtk_drive": Dataset(
        "rtk_drive",
        tuple(f"{GNSS_IMU}/{p}" for p in RTK_FILES),
        _build_copy(*(Path(p).name for p in RTK_FILES)),
    ),
    "mavlink": Dataset(
        "mavlink",
        (f"{DRONEKIT}/log171.bin", f"{UAVLOGVIEWER}/test/testlogfiles/vtol.tlog"),
        _build_copy("arducopter_real_log171.bin", "sitl_vtol.tlog"),
    ),
}


def mirrored(url: str, mirror: str | None) -> str:
    """``url`` itself, or its copy under ``mirror`` at ``<host>/<path>``."""
    if not mirror:
        return url
    u = urllib.parse.urlsplit(url)
    return f"{mirror.rstrip('/')}/{u.netloc}{u.path}"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _download(url: str, dest: Path, say: Callable[[str], None]) -> None:
    tmp = dest.with_name(dest.name + ".part")
    try:
        with urllib.request.urlopen(url, timeout=60) as r, tmp.open("wb") as f:
            shutil.copyfileobj(r, f, 1 << 20)
    except (OSError, ValueError) as e:
        tmp.unlink(missing_ok=True)
        raise FetchError(f"cannot download {url}: {getattr(e, 'reason', None) or e}") from e
    tmp.replace(dest)
    say(f"  {url}: {dest.stat().st_size:,} bytes, sha256 {sha256(dest)}")


def verify(folder: Path, name: str) -> None:
    """Every pinned file of dataset ``name`` in ``folder`` has its SHA-256 (raises :class:`FetchError`)."""
    for key, want in SHA256.items():
        ds, rel = key.split("/", 1)
        if ds != name:
            continue
        if "*" in rel:
            files = sorted(folder.glob(rel))
            if not files:
                raise FetchError(f"{name}: no {rel} was produced")
            got = hashlib.sha256("".join(f"{f.name} {sha256(f)}\n" for f in files).encode()).hexdigest()
        elif not (folder / rel).is_file():
            raise FetchError(f"{name}: {rel} was not produced")
        else:
            got = sha256(folder / rel)
        if got != want:
            raise FetchError(f"{name}: {rel} has sha256 {got}, expected {want} (the upstream file changed?)")


def fetch(
    names: list[str], dest: Path, mirror: str | None = None, keep: bool = False, say: Callable[[str], None] = print
) -> list[Path]:
    """Fetch datasets ``names`` into ``dest/<name>`` (skipping those already there and verified); returns their
    folders. Originals are downloaded into ``dest/_downloads`` and removed afterwards unless ``keep``."""
    dest.mkdir(parents=True, exist_ok=True)
    downloads = dest / "_downloads"
    done: list[Path] = []
    for name in names:
        ds = DATASETS[name]
        final = dest / name
        if final.is_dir():
            try:
                verify(final, name)
                say(f"{name}: already in {final}")
                done.append(final)
                continue
            except FetchError as e:
                say(f"{name}: {e}; fetching again")
        say(f"{name}:")
        downloads.mkdir(exist_ok=True)
        src = []
        for i, url in enumerate(ds.originals):
            p = downloads / f"{name}.{i}.{Path(urllib.parse.urlsplit(url).path).name}"
            _download(mirrored(url, mirror), p, say)
            src.append(p)
        work = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=dest))
        try:
            try:
                ds.build(src, work)
            except (OSError, ValueError, zipfile.BadZipFile, IndexError, KeyError) as e:
                raise FetchError(f"{name}: cannot extract: {e}") from e
            verify(work, name)
            if final.exists():
                shutil.rmtree(final)
            work.rename(final)
        finally:
            if work.exists():
                shutil.rmtree(work)
            if not keep:
                for p in src:
                    p.unlink(missing_ok=True)
        say(f"{name}: {final} (checked)")
        done.append(final)
    if not keep and downloads.is_dir() and not any(downloads.iterdir()):
        downloads.rmdir()
    return done


def main(args) -> int:
    """``companion data fetch|where`` (``args`` from the CLI parser)."""
    from companion.analysis.data import paths

    prog = f"companion data {args.data_cmd}"
    if args.data_cmd == "where":
        for n in paths.DATASETS:
            print(f"{n}: {paths.find(n) or 'not found'}")
        print("searched: " + ", ".join(str(r) for r in paths.roots()))
        return 0
    names = args.only or list(DATASETS)
    unknown = [n for n in names if n not in DATASETS]
    if unknown:
        print(f"{prog}: error: unknown dataset {unknown[0]} (choose from {', '.join(DATASETS)})", file=sys.stderr)
        return 2
    try:
        fetch(names, args.dest or paths.cache_dir(), args.mirror, args.keep)
    except (FetchError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    return 0
