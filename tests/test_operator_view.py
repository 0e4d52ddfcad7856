"""What an operator looks at: `companion --version`, progress output only on a terminal, the per-run report page,
self-explaining figures, and the decoded MAVLink channels of a recording with the Foxglove layout that shows them."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np
import pytest

from .conftest import shared_data
from .e2e_util import BIN

ROOT = Path(__file__).resolve().parents[1]


def test_version_prints_the_package_version() -> None:
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    r = subprocess.run([str(BIN / "companion"), "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"companion {want}", (r.stdout, r.stderr)


def test_no_progress_bar_into_a_pipe() -> None:
    """stderr is a pipe here: the replay's lines come out with no carriage-return progress updates before them."""
    path = shared_data("mavlink", "sitl_vtol.tlog")
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--allow-slow-imu"], capture_output=True,
                       timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert b"\r" not in r.stderr and b"it/s" not in r.stderr, r.stderr[:300]


def test_experiment_progress_only_on_a_terminal(tmp_path: Path, monkeypatch, capsys) -> None:
    """The Monte Carlo bar of `experiment --runs N` is not drawn into a file or pipe either."""
    import sys

    from companion.analysis import experiment

    monkeypatch.setattr(sys.stderr, "isatty", lambda: False, raising=False)
    monkeypatch.setattr(experiment, "run_once", _tiny_run(experiment))
    experiment.run_experiment(tmp_path, vision=False, seed=0, runs=2)
    assert "monte carlo" not in capsys.readouterr().err


def _tiny_run(experiment):
    real = experiment.run_once
    cache: dict = {}

    def run(seed, vision, paper_case=False, cfg=None, vision_mode=experiment.VISION_MODE):
        if "r" not in cache:
            cache["r"] = real(seed, vision, paper_case, cfg, vision_mode)
        return cache["r"]

    return run


# ---- the report page ------------------------------------------------------------------------------------------
VTOL = "sitl_vtol.tlog"  # RAW_IMU at 3.8 Hz: run with --allow-slow-imu, it is a DEGRADED run


@pytest.fixture(scope="module")
def vtol_report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    path = shared_data("mavlink", VTOL)
    r = subprocess.run([str(BIN / "companion"), "replay", str(path), "--allow-slow-imu", "--quiet", "--report",
                        str(out)], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    pages = list(out.glob("*.html"))
    assert len(pages) == 1 and f"wrote {pages[0]}" in r.stdout, (pages, r.stdout)
    return pages[0]


def test_report_page_is_self_contained_names_the_log_and_shows_degraded(vtol_report: Path) -> None:
    text = vtol_report.read_text()
    assert f"<title>companion replay: {VTOL}</title>" in text and f"<h1>companion replay: {VTOL}</h1>" in text
    assert '<p class="degraded">DEGRADED: IMU at 3.8 Hz is below 40 Hz' in text
    assert not re.search(r"https?://", text), re.search(r".{60}https?://.{60}", text)  # nothing from a network
    srcs = re.findall(r'<(?:img|script|link|iframe)[^>]*(?:src|href)="([^"]*)"', text)
    assert len(srcs) >= 5 and all(s.startswith("data:image/png;base64,") for s in srcs), [s[:40] for s in srcs]
    for want in ("IMU</td><td>795 samples, 3.8 Hz (RAW_IMU)", "<td>gps_pos</td>", "yaw (heading)",
                 "filter resets", "North–east track"):  # fmt: skip
        assert want in text, want
    assert re.search(r"gated [1-9]\d*", text)  # this degraded flight gates GPS fixes, and the page says how many


def test_report_of_a_normal_run_has_no_degraded_mark() -> None:
    from companion.analysis import report

    text = report.page("companion replay: x.tlog", facts=[("log", "x.tlog")], degraded=None)
    assert "DEGRADED" not in text and "<h1>companion replay: x.tlog</h1>" in text


def test_report_in_a_headless_browser(vtol_report: Path, tmp_path: Path) -> None:
    """The page in a real Chromium (Debian's package; `.ci/run` installs it): it loads with no console error, no
    failed load and no exception, every figure decodes, and a screenshot is saved beside it."""
    from .browser_util import find_chromium, load_page

    exe = find_chromium()
    if exe is None:
        pytest.skip("no Chromium installed (apt-get install chromium; .ci/run does)")
    shot = vtol_report.with_suffix(".png")
    got = load_page(exe, vtol_report, shot)
    assert got["errors"] == [], got["errors"]
    assert len(got["images"]) >= 5 and all(got["images"]), got["images"]
    assert f"companion replay: {VTOL}" in got["text"] and "DEGRADED: IMU at 3.8 Hz" in got["text"]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000


def test_the_browser_check_sees_errors(tmp_path: Path) -> None:
    """The check above can fail: a console error and a missing image are reported."""
    from .browser_util import find_chromium, load_page

    exe = find_chromium()
    if exe is None:
        pytest.skip("no Chromium installed (apt-get install chromium; .ci/run does)")
    bad = tmp_path / "bad.html"
    bad.write_text('<html><body><script>console.error("boom")</script><img src="missing.png"></body></html>')
    got = load_page(exe, bad, tmp_path / "bad.png")
    assert "console: boom" in got["errors"] and any("missing.png" in e for e in got["errors"]), got
    assert got["images"] == [False]


# ---- figures that explain themselves -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def vtol_replay():
    from companion.onboard.config import load_config
    from companion.record.replay import Replayer

    return Replayer(load_config(None), allow_slow_imu=True, progress=False).run(shared_data("mavlink", VTOL))


UNIT = re.compile(r"\[[^\]]+\]")


def _check_figure(name: str, fig) -> None:
    """Every axes: a y label with a unit, an x label with a unit unless it shares the bottom panel's; every
    coloured artist in the legend (by its label, or by colour and line style for the repeats of one)."""
    from matplotlib.colors import to_hex

    legends = [lg for lg in [*fig.legends, *(ax.get_legend() for ax in fig.axes)] if lg is not None]
    assert fig.get_suptitle(), name
    for ax in fig.axes:
        where = f"{name}: {ax.get_title()!r}"
        assert UNIT.search(ax.get_ylabel()), (where, ax.get_ylabel())
        shared = len(ax.get_shared_x_axes().get_siblings(ax)) > 1
        if not shared or ax.get_subplotspec().is_last_row():
            assert UNIT.search(ax.get_xlabel()), (where, ax.get_xlabel())
        lg = ax.get_legend()
        assert lg is not None, where
        in_legend = {t.get_text() for t in lg.get_texts()}
        artists = [*ax.lines, *ax.collections]
        keys = {}
        for a in artists:
            c = a.get_color() if hasattr(a, "get_linestyle") and a in ax.lines else a.get_facecolor()
            key = (to_hex(np.atleast_2d(c)[0] if not isinstance(c, str) else c),
                   a.get_linestyle() if a in ax.lines else "band", a.get_marker() if a in ax.lines else "")
            if not a.get_label().startswith("_"):
                assert a.get_label() in in_legend, (where, a.get_label(), in_legend)
                keys[key] = a.get_label()
        for a in artists:
            if a.get_label().startswith("_"):
                c = a.get_color() if a in ax.lines else np.atleast_2d(a.get_facecolor())[0]
                key = (to_hex(c), a.get_linestyle() if a in ax.lines else "band", a.get_marker() if a in ax.lines
                       else "")  # fmt: skip
                assert key in keys, (where, "an unlabelled artist of a colour the legend does not explain", key)
    assert legends


def test_every_figure_explains_itself(vtol_replay) -> None:
    from companion.analysis.replay_plots import figures

    figs = figures(vtol_replay, 60.0, VTOL, "IMU at 3.8 Hz")
    assert set(figs) == {"state", "position", "track", "innovations", "reference_difference"}
    for name, fig in figs.items():
        _check_figure(name, fig)
        assert VTOL in fig.get_suptitle() and any("DEGRADED" in t.get_text() for t in fig.texts), name
    # Orange/red mean one thing each: "rejected" is not the colour of any innovation component.
    inn = figs["innovations"]
    from matplotlib.colors import to_hex

    comp = {to_hex(ln.get_color()) for ax in inn.axes[0::2] for ln in ax.lines}
    rej = {to_hex(ln.get_color()) for ax in inn.axes[1::2] for ln in ax.lines if ln.get_label() == "rejected"}
    assert rej and not rej & comp, (rej, comp)
    labels = {t.get_text() for t in figs["track"].axes[0].get_legend().get_texts()}
    assert {"GPS fix, fused", "GPS fix, gated", "estimate"} <= labels, labels


def test_state_figure_yaw_unwrapped_and_limits_robust_to_resets(vtol_replay) -> None:
    """Yaw is drawn without ±180° jumps; the velocity-down panel is not swamped by the band of a reset (here the
    ±300 m/s after GPS-velocity gate timeouts): its limits stay near the curve, the resets are marked."""
    from companion.analysis.replay_plots import state_figure

    t = np.array([x for x, _ in vtol_replay.estimates])
    E = [e for _, e in vtol_replay.estimates]
    _check_figure("state", state_figure(t, E)[0])  # the figure as the tests of the filter make it, too
    _, axes = state_figure(t, E, statuses=vtol_replay.statuses)
    yaw = axes[0, 2].lines[0].get_ydata()
    assert np.max(np.abs(np.diff(yaw))) < 180 and np.ptp(yaw) > 360  # turns more than once, no wrap drawn (~360)
    vd = axes[1, 2]
    band = vd.collections[0].get_paths()[0].vertices[:, 1]
    lo, hi = vd.get_ylim()
    assert np.ptp(band) > 500 and hi - lo < 0.5 * np.ptp(band), (np.ptp(band), (lo, hi))
    assert "reset to a fix after a gate timeout" in {t.get_text() for t in vd.get_legend().get_texts()}


# ---- Foxglove: decoded MAVLink, the estimate with σ, ENU, the layout -----------------------------------------
@pytest.fixture(scope="module")
def vtol_recording(tmp_path_factory) -> Path:
    """The replay of the VTOL tlog through the service, recorded (the same recorder as `companion run`)."""
    from companion.onboard.config import load_config
    from companion.record.replay import Replayer

    out = tmp_path_factory.mktemp("rec") / "vtol.mcap"
    replayer = Replayer(load_config(None), allow_slow_imu=True, progress=False, out_mcap=out)
    res = replayer.run(shared_data("mavlink", VTOL))
    vtol_final_sd_yaw_deg.append(float(np.degrees(res.estimates[-1][1].sd_euler_rad[2])))
    return out


vtol_final_sd_yaw_deg: list[float] = []  # the replay's own final yaw σ, beside its recording


def _read(path: Path) -> tuple[dict, dict[str, list]]:
    """(topic → (schema name, schema encoding, message encoding, schema)), topic → decoded messages."""
    import json

    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap.reader import make_reader

    channels: dict = {}
    msgs: dict[str, list] = {}
    classes: dict = {}
    with path.open("rb") as f:
        for schema, ch, m in make_reader(f).iter_messages():
            if ch.topic not in channels:
                body = json.loads(schema.data) if schema.encoding == "jsonschema" else None
                channels[ch.topic] = (schema.name, schema.encoding, ch.message_encoding, body)
            if ch.message_encoding == "json":
                msgs.setdefault(ch.topic, []).append(json.loads(m.data))
            else:
                if schema.id not in classes:
                    pool = descriptor_pool.DescriptorPool()
                    for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                        pool.Add(fd)
                    classes[schema.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                msgs.setdefault(ch.topic, []).append(classes[schema.id].FromString(m.data))
    return channels, msgs


def test_recording_has_decoded_mavlink_channels_with_schemas(vtol_recording: Path) -> None:
    from companion.adapters.mavlink_io import mavlink
    from companion.proto import recording_pb2

    channels, msgs = _read(vtol_recording)
    for topic in ("/mavlink/in/RAW_IMU", "/mavlink/in/GPS_RAW_INT", "/mavlink/in/HEARTBEAT",
                  "/mavlink/out/ATTITUDE", "/mavlink/out/VISION_POSITION_ESTIMATE"):  # fmt: skip
        mtype = topic.rsplit("/", 1)[1]
        assert channels[topic][:3] == (f"mavlink.{mtype}", "jsonschema", "json"), channels.get(topic)
        props = channels[topic][3]["properties"]
        assert all(set(m) == set(props) for m in msgs[topic]), topic
    assert channels["/mavlink/in/RAW_IMU"][3]["properties"]["xgyro"]["description"] == "[mrad/s]"
    assert len(msgs["/mavlink/in/RAW_IMU"]) == 795 and len(msgs["/mavlink/in/GPS_RAW_INT"]) == 799
    # Beside the raw frames replay reads, and the same: each decoded RAW_IMU is its raw frame (by seq), field by field.
    raw = {f.seq: f.data for f in (recording_pb2.RawFrame.FromString(x.SerializeToString())
                                   for x in msgs["/mavlink/in"])}  # fmt: skip
    parser = mavlink.MAVLink(None)
    for d in msgs["/mavlink/in/RAW_IMU"][::50]:
        m = parser.parse_buffer(raw[d["seq"]])[0]
        assert m.get_type() == "RAW_IMU" and all(d[k] == getattr(m, k) for k in m.get_fieldnames()), d
    sent = [parser.parse_buffer(recording_pb2.RawFrame.FromString(x.SerializeToString()).data)
            for x in msgs["/mavlink/out"]]  # fmt: skip
    n_attitude = sum(1 for ms in sent for m in ms or [] if m.get_type() == "ATTITUDE")
    assert len(msgs["/mavlink/out/ATTITUDE"]) == n_attitude > 600  # every ATTITUDE we sent


def test_recording_has_the_estimate_with_sigma_and_an_enu_frame(vtol_recording: Path) -> None:
    from scipy.spatial.transform import Rotation

    channels, msgs = _read(vtol_recording)
    est = msgs["/estimate"]
    assert channels["/estimate"][:3] == ("companion.Estimate", "jsonschema", "json")
    assert len(est) == len(msgs["/estimate/location"]) > 600  # at the estimate rate
    assert all(e["sd_yaw_deg"] > 0 for e in est) and len(est[-1]["sd_pos_ned_m"]) == 3
    assert est[-1]["sd_yaw_deg"] == pytest.approx(vtol_final_sd_yaw_deg[-1], rel=1e-9)  # the replay's final yaw σ
    tf = msgs["/tf"]
    pairs = {(t.parent_frame_id, t.child_frame_id) for t in tf}
    assert pairs == {("enu", "ned"), ("ned", "base_link")}
    q = next(t.rotation for t in tf if t.parent_frame_id == "enu")
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()  # columns: the ned axes in enu
    np.testing.assert_allclose(R, [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)  # north = y, east = x, down = -z


def _layout_refs(layout: dict) -> tuple[set[str], set[tuple[str, str]], set[str]]:
    """(topics, (topic, field) of message paths, tf frames) that the layout's panels name."""
    topics: set[str] = set()
    fields: set[tuple[str, str]] = set()
    frames: set[str] = set()
    for panel, cfg in layout["configById"].items():
        for p in cfg.get("paths", []):
            topic, _, field = p["value"].partition(".")
            topics.add(topic)
            fields.add((topic, re.sub(r"\[\d+\]$", "", field)))
        if "topicPath" in cfg:
            topics.add(cfg["topicPath"])
        topics |= set(cfg.get("topicColors", {})) | set(cfg.get("topics", {}))
        if panel.startswith("3D!"):
            frames.add(cfg["followTf"])
            frames |= {k.removeprefix("frame:") for k in cfg.get("transforms", {})}
    return topics, fields, frames


def test_foxglove_layout_names_channels_that_exist(vtol_recording: Path) -> None:
    import json

    layout = json.loads((ROOT / "docs" / "foxglove_layout.json").read_text())
    topics, fields, frames = _layout_refs(layout)
    channels, msgs = _read(vtol_recording)
    assert topics and topics <= {t for t in channels if msgs.get(t)}, topics - set(channels)
    for topic, field in fields:
        assert field in channels[topic][3]["properties"], (topic, field)
    tf_frames = {f for t in msgs["/tf"] for f in (t.parent_frame_id, t.child_frame_id)}
    assert frames <= tf_frames, frames - tf_frames
    panels = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Map", "Plot", "RawMessages"} <= panels

    def leaves(node) -> set[str]:
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == set(layout["configById"])  # every configured panel is placed, no other


# ---- --report of experiment and validate ------------------------------------------------------------------------
def _self_contained(page: Path, title: str, n_figures: int) -> str:
    text = page.read_text()
    assert f"<h1>{title}</h1>" in text and not re.search(r"https?://", text)
    srcs = re.findall(r'(?:src|href)="([^"]*)"', text)
    assert len(srcs) == n_figures and all(s.startswith("data:image/png;base64,") for s in srcs), len(srcs)
    return text


def test_experiment_report(tmp_path: Path) -> None:
    r = subprocess.run([str(BIN / "companion"), "experiment", "paper", "--out", str(tmp_path / "out"), "--report",
                        str(tmp_path / "rep")], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    page = tmp_path / "rep" / "experiment_paper_vision.html"
    assert f"wrote {page}" in r.stdout
    text = _self_contained(page, "companion experiment paper (GPS/INS with vision)", 1)
    assert "summary.heading_sd_deg_60s" in text and "fig7.png" in text


def test_validate_rtk_report(tmp_path: Path, capsys) -> None:
    from companion.analysis.validation import rtk

    shared_data("rtk_drive", "imu_1934.csv")
    assert rtk.main(["--out", str(tmp_path / "out"), "--duration", "110", "--no-peer", "--report",
                     str(tmp_path / "rep")]) == 0  # fmt: skip
    page = tmp_path / "rep" / "validate_rtk.html"
    assert f"wrote {page}" in capsys.readouterr().out
    text = _self_contained(page, "companion validate rtk: the rtklibexplorer car drive", 5)
    assert "outage-end horizontal RMS" in text  # the printed table


def test_validate_euroc_report(tmp_path: Path) -> None:
    from companion.cli import main

    shared_data("euroc_v1_01", "imu0.csv")
    assert main(["validate", "euroc", "--out", str(tmp_path / "out"), "--duration", "25", "--no-peer", "--report",
                 str(tmp_path / "rep")]) == 0  # fmt: skip
    n = len(list((tmp_path / "out").glob("*.png")))
    text = _self_contained(tmp_path / "rep" / "validate_euroc.html", "companion validate euroc: EuRoC V1_01", n)
    assert n >= 3 and "heading_nees.png" in text
