"""EuRoC / ASL dataset folders (ETH ASL "EuRoC MAV" layout; what Kalibr's bagcreater, OpenVINS,
VINS-Fusion, ORB-SLAM and evo read):

    FOLDER/mav0/
      cam0/sensor.yaml                camera: T_BS, rate_hz, resolution, intrinsics, distortion
      cam0/data.csv                   #timestamp [ns],filename
      cam0/data/<ns>.png              8-bit grey (EuRoC: 752x480)
      imu0/sensor.yaml                imu: T_BS (identity: body = IMU), rate_hz, noise densities
      imu0/data.csv                   #timestamp [ns],w_RS_S_x [rad s^-1],...,a_RS_S_z [m s^-2]
      state_groundtruth_estimate0/data.csv
                                      #timestamp, p_RS_R_x [m], ..., q_RS_w [], q_RS_x [], ...,
                                      v_RS_R_x [m s^-1], ..., b_w_RS_S_x [rad s^-1], ..., b_a_RS_S_z [m s^-2]
      vicon0/data.csv                 #timestamp [ns], p_RS_R_x [m], ..., q_RS_z []   (+ sensor.yaml T_BS)

Meaning: R = the truth's world frame, S = the sensor frame of that folder (state estimate: the body;
vicon0: the marker frame, T_BS = body <- marker), quaternions Hamilton, scalar first, rotating S
into R; ``v_RS_R`` world-frame velocity; ``w_RS_S``/``a_RS_S`` gyro (rad/s) and specific force
(m/s²) in the IMU frame. Stamps are integer nanoseconds on one clock, read as int64 (never float:
1.4e18 ns in a double loses ~256 ns) and turned into seconds of the log's clock as ``ns × 1e-9``
(DESIGN.md), exact to the double's 0.24 µs at epoch times.

The reader accepts the headers' spacing and units loosely (the names must match, in order), CRLF
line ends, a UTF-8 BOM, the ground truth's ``#timestamp`` without ``[ns]``; anything else is a
one-line FlightError naming the file, the line and the problem. Truth: ``state_groundtruth_
estimate0`` if present, else ``vicon0`` (body pose = ``T_R_V @ inv(T_BS_vicon)``), else none; a
``--truth`` file replaces it. Calibration: cam0/sensor.yaml (with imu0's T_BS), then the run's
patches; without cam0/sensor.yaml the defaults or ``--calib``. Images are read when the frontends
need them (``frontends.logs.images.LazyImages``).
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from frontends.config import FrontendConfig
from frontends.core.calib import Calibration, resolve
from frontends.core.calibfiles import euroc_body_T, euroc_camera_table
from frontends.core.errors import FlightError
from frontends.core.files import check_regular
from frontends.core.flight import Flight, ImuData, Tags, Truth
from frontends.core.geometry import inv_T, make_T, quat_wxyz_to_R
from frontends.logs.images import LazyImages
from frontends.logs.vicon import _resolve_truth

log = logging.getLogger(__name__)

__all__ = ["read_euroc", "find_mav0", "sniff_euroc", "ns_to_s", "s_to_ns", "CAM_HEADER", "IMU_HEADER",
           "GT_HEADER", "VICON_HEADER"]

CAM_HEADER = "#timestamp [ns],filename"
IMU_HEADER = ("#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
              "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]")
GT_HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
             "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
             "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")
VICON_HEADER = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"
MAX_CSV_BYTES = 2 * 2**30


def ns_to_s(ns) -> np.ndarray:
    """Integer nanoseconds -> float seconds (``ns × 1e-9``, split so the int64 is never rounded)."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // 10**9).astype(float) + (ns % 10**9).astype(float) * 1e-9


def s_to_ns(t, origin_ns: int = 0) -> np.ndarray:
    """Float seconds -> integer nanoseconds (+ origin_ns)."""
    t = np.asarray(t, dtype=float)
    whole = np.floor(t)
    return whole.astype(np.int64) * 10**9 + np.rint((t - whole) * 1e9).astype(np.int64) + np.int64(origin_ns)


def _names(header: str) -> list:
    """'#timestamp [ns], p_RS_R_x [m]' -> ['timestamp', 'p_RS_R_x']."""
    return [f.split("[")[0].strip().lstrip("#").strip() for f in header.split(",")]


def sniff_euroc(path: Path, head: bytes = b"") -> bool:
    """A folder holding mav0/, mav0/ itself, or a folder with cam0/data.csv."""
    return path.is_dir() and ((path / "mav0").is_dir() or path.name == "mav0" or (path / "cam0" / "data.csv").is_file())


def find_mav0(path) -> Path:
    """The ``mav0`` folder of FOLDER (FOLDER/mav0, or FOLDER itself when it is mav0 or holds
    cam0/ directly). One-line errors for a missing folder or one that is not EuRoC."""
    path = Path(path)
    if not path.exists():
        raise FlightError(f"{path}: no such file or folder")
    if not path.is_dir():
        raise FlightError(f"{path}: not a folder (an EuRoC/ASL log is a folder holding mav0/)")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "cam0").is_dir():
        return path
    inside = sorted(p.name for p in path.iterdir())[:8]
    raise FlightError(f"{path}: not an EuRoC/ASL folder: no mav0/ inside (found: {', '.join(inside) or 'nothing'})")


def _read_csv(path: Path, header: str, n_cols=None, what: str = ""):
    """(ns (N,) int64, rows: the other fields as strings, line numbers (N,)). Header names checked."""
    if not path.is_file():
        raise FlightError(f"{path}: missing ({what})" if what else f"{path}: missing")
    check_regular(path, "file", FlightError, MAX_CSV_BYTES)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise FlightError(f"{path}: cannot read: {e}") from None
    lines = text.splitlines()
    if not lines or not lines[0].lstrip().startswith("#"):
        raise FlightError(f"{path}: line 1: no header (expected {header!r})")
    want, got = _names(header), _names(lines[0])
    n_cols = (len(want),) if n_cols is None else n_cols
    if got[0] != "timestamp" or len(got) not in n_cols or got != want[:len(got)]:
        raise FlightError(f"{path}: line 1: header {lines[0].strip()!r} is not {header!r}")
    ncol = len(got)
    ns, rows, where = [], [], []
    for i, line in enumerate(lines[1:], start=2):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = [x.strip() for x in s.split(",")]
        if len(f) != ncol:
            raise FlightError(f"{path}: line {i}: {len(f)} fields, the header has {ncol}")
        try:
            v = int(f[0])
        except ValueError:
            raise FlightError(f"{path}: line {i}: timestamp {f[0]!r} is not an integer (nanoseconds)") from None
        if not 0 <= v < 2**63:
            raise FlightError(f"{path}: line {i}: timestamp {f[0]} is out of range")
        ns.append(v)
        rows.append(f[1:])
        where.append(i)
    if not ns:
        raise FlightError(f"{path}: no data rows")
    return np.array(ns, dtype=np.int64), rows, np.array(where)


def _floats(path: Path, rows: list, line_no) -> np.ndarray:
    try:
        a = np.array(rows, dtype=float)
    except ValueError:
        for i, r in enumerate(rows):
            for x in r:
                try:
                    float(x)
                except ValueError:
                    raise FlightError(f"{path}: line {line_no[i]}: {x!r} is not a number") from None
        raise
    bad = ~np.all(np.isfinite(a), axis=1)
    if np.any(bad):
        raise FlightError(f"{path}: line {line_no[int(np.flatnonzero(bad)[0])]}: non-finite value")
    return a


def _increasing(path: Path, ns: np.ndarray, what: str, line_no) -> None:
    d = np.diff(ns)
    if np.any(d <= 0):
        i = int(np.flatnonzero(d <= 0)[0])
        raise FlightError(f"{path}: line {line_no[i + 1]}: {what} time stamp {ns[i + 1]} is not after the "
                          f"previous one ({ns[i]})")


def _truth(gdir: Path) -> Truth:
    name = gdir.name
    T_B_S = euroc_body_T(gdir / "sensor.yaml", FlightError) if (gdir / "sensor.yaml").is_file() else None
    gt = not (name.startswith("vicon") or name.startswith("leica"))
    f = gdir / "data.csv"
    ns, rows, lno = _read_csv(f, GT_HEADER if gt else VICON_HEADER, n_cols=(8, 11, 17) if gt else (8,))
    _increasing(f, ns, "truth", lno)
    a = _floats(f, rows, lno)
    q = a[:, 3:7]
    norm = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norm - 1) > 1e-3):
        i = int(np.argmax(np.abs(norm - 1)))
        raise FlightError(f"{f}: line {lno[i]}: quaternion norm {norm[i]:.4f}, expected 1 (q_RS_w first)")
    R, p = quat_wxyz_to_R(q / norm[:, None]), a[:, 0:3]
    v = a[:, 7:10] if a.shape[1] >= 10 else None
    if T_B_S is not None and not np.allclose(T_B_S, np.eye(4)):
        T = make_T(R, p) @ inv_T(T_B_S)                 # T_R_B = T_R_S @ T_S_B
        R, p = T[:, :3, :3], T[:, :3, 3]
        v = None                                        # a marker's velocity is not the body's
    return Truth(ns_to_s(ns), p.copy(), R, None if v is None else v.copy(), None)


def read_euroc(path, truth=None, config: FrontendConfig | None = None, calib_patches=(), cam: str = "cam0",
               imu: str = "imu0") -> Flight:
    """Read an EuRoC/ASL folder (the one holding mav0/, or mav0/ itself) into a Flight: packets at
    the camera's stamps without tag detections (the frontends detect them in the images), the IMU
    at its own rate, the truth, the calibration (see the module docstring)."""
    root = Path(path)
    mav0 = find_mav0(root)
    cdir = mav0 / cam
    if not cdir.is_dir():
        have = sorted(p.name for p in mav0.iterdir() if p.is_dir())
        raise FlightError(f"{mav0}: {cam}/: missing (folders in mav0: {', '.join(have) or 'none'})")
    ns, rows, lno = _read_csv(cdir / "data.csv", CAM_HEADER, what=f"an EuRoC/ASL folder needs mav0/{cam}/data.csv")
    _increasing(cdir / "data.csv", ns, "image", lno)
    files = []
    for i, r in enumerate(rows):
        name = r[0]
        if not name or Path(name).is_absolute() or ".." in Path(name).parts:
            raise FlightError(f"{cdir / 'data.csv'}: line {lno[i]}: bad file name {name!r}")
        f = cdir / "data" / name
        if not f.is_file():
            raise FlightError(f"{cdir / 'data.csv'}: line {lno[i]}: image {name}: no such file in {cdir / 'data'}")
        files.append(f)

    calib, info = Calibration.default(), {}
    if (cdir / "sensor.yaml").is_file():
        imu_yaml = mav0 / imu / "sensor.yaml"
        table, info = euroc_camera_table(cdir / "sensor.yaml", imu_yaml if imu_yaml.is_file() else None, FlightError)
        calib = calib.patched(table, str(cdir / "sensor.yaml"))
    else:
        log.info("%s: no sensor.yaml: the camera from --calib, [calibration] or the defaults", cdir)
    if calib_patches:
        calib = resolve(calib, calib_patches)

    stream = None
    idir = mav0 / imu
    if (idir / "data.csv").is_file():
        ins, irows, ilno = _read_csv(idir / "data.csv", IMU_HEADER)
        _increasing(idir / "data.csv", ins, "IMU", ilno)
        a = _floats(idir / "data.csv", irows, ilno)
        stream = ImuData(ns_to_s(ins), a[:, 0:3], a[:, 3:6])
    elif idir.exists():
        raise FlightError(f"{idir / 'data.csv'}: missing ({imu}/ is there but has no data.csv)")

    tr, source = None, None
    if truth is None:
        for name in ("state_groundtruth_estimate0", "vicon0"):
            if (mav0 / name / "data.csv").is_file():
                tr, source = _truth(mav0 / name), name
                break
    else:
        tr, source = _resolve_truth(truth, (config or FrontendConfig()).euler), str(truth)

    images = LazyImages(files, (calib.camera.width_px, calib.camera.height_px))
    images[0]                       # the first image now: a wrong size or format fails before any work
    n = len(files)
    name = (mav0.parent.name if mav0.name == "mav0" else mav0.name) or "euroc"
    meta = {"format": "euroc", "path": str(root), "mav0": str(mav0), "camera": cam, "truth_source": source,
            "first_stamp_ns": int(ns[0])}
    if info.get("imu_noise"):
        meta["imu_noise_in_file"] = info["imu_noise"]
        log.info("%s: IMU noise in the file %s (the run uses [imu]: set it there to use these)",
                 idir / "sensor.yaml", info["imu_noise"])
    return Flight(name=name, t=ns_to_s(ns), tags=[Tags.empty() for _ in range(n)], calib=calib, images=images,
                  imu=stream, truth=tr, meta=meta)
