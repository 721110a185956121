"""Structure from motion with pycolmap: SIFT, sequential matching, then GNSS-initialised BA, global or
incremental mapping.

Monocular SfM gives camera poses and a sparse cloud up to an unknown similarity; the dense and
scale stages build on it. Known intrinsics (from drive.json) are held fixed, which makes a
forward-moving road camera much better conditioned; otherwise one SIMPLE_RADIAL camera is
estimated for the whole drive. Broken tracks give several models: all are kept, model 0 is the
largest.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from storage.pointcloud import Cloud, write_las
from storage.stage import Stage, StageError, StageIO
from storage.stage_cli import stage_main
from storage.tables import read_rows, table_meta, write_table


@dataclass(frozen=True)
class SfmParams:
    max_features: int = 4096
    upright_sift: bool = True  # a survey camera does not roll: orientation-free SIFT matches more reliably
    peak_threshold: float = 0.002  # SIFT contrast threshold; COLMAP's 0.0067 finds too little on asphalt
    max_image_size: int = 1600
    overlap: int = 8  # sequential neighbours matched per image
    vocab_tree_path: str = ""  # a COLMAP vocabulary tree file enables loop closure
    use_known_intrinsics: bool = True
    focal_px: float = 0.0  # a bare video's focal length in pixels (principal point at the picture's centre); 0 = none
    # auto: GNSS + mounting pitch initial poses refined by bundle adjustment when the drive has both (survey
    # vehicles do); else, with known intrinsics, global SfM (GLOMAP: rotation averaging, then every keyframe
    # positioned at once); else COLMAP's incremental mapper, which estimates the lens. On road drives the
    # incremental mapper falls into the planar two-fold ambiguity (a 'diving' camera): on the rendered 10 s drive
    # without its GNSS, with the true intrinsics, its path was 20.8% of the path length off (RMS after a
    # similarity), global SfM's 0.07%. A mapper that still splits the drive after a relaxed pass hands it to global
    # SfM at COLMAP's prior focal (`_map`)
    pose_init: str = "auto"  # auto | gnss | global | pitch_focal | height_focal | mapper
    camera_pitch_deg: float | None = None  # mounting pitch (negative looks down); None: from drive.json
    camera_height_m: float = 0.0  # the camera's height over the road; 0: drive.json's (see focal_from_height)
    gnss_window: int = 6  # keyframes each side for the local line fit that smooths GNSS positions and heading
    ba_rounds: int = 4
    min_model_size: int = 3
    init_min_tri_angle: float = 4.0  # degrees; COLMAP's 16 rejects most forward-driving pairs
    init_min_inliers: int = 30
    abs_pose_min_inliers: int = 15
    # One thread: with two, COLMAP's per-thread RANSAC generators and BA change the poses by centimetres
    # from run to run (and a pothole can appear or vanish); more threads are faster but not reproducible.
    num_threads: int = 1
    seed: int = 0
    # a road is nearly a plane: above this homography/essential inlier ratio COLMAP calls a pair planar and
    # initialises from a homography, whose two-fold ambiguity gave the mirror-image trajectory; 1.0 keeps E
    max_h_inlier_ratio: float = 1.0
    # GNSS fixes as position priors (metres, 1 sigma horizontal; 0 = off); with them the SfM frame is local
    # ENU metres. Off by default: on rendered drives they did not remove the planar-ambiguity error.
    gnss_prior_sigma_m: float = 0.0
    # From this many keyframes on (0 = never), COLMAP's global BA runs first on a reduced set of points (those
    # that other points already constrain are left out, then refined with the poses fixed). On the real 40 s walk
    # (144 keyframes) mapping took 221 s instead of 490 and its one model stopped bending (level's road plane held
    # 63% of the dense cloud instead of 7%); on laila's 15 stills, where BA is cheap anyway, it gave 16 pothole
    # calls instead of 7, the extra ones 7-9 m away on flat road: small models keep every point
    ba_prune_points_from: int = 50
    mapper_options: dict = field(default_factory=dict)  # extra IncrementalPipelineOptions, dotted keys
    # when the mapper splits the drive and its largest model holds less than this share of the keyframes, map
    # once more with relaxed registration (fewer inliers, forward-motion initial pairs) and keep the larger model
    stitch_below: float = 0.9
    # without intrinsics, hand the lens the incremental mapper estimated to global SfM, which maps the drive again
    # with the focal held and k1 refined. Off: on the real 40 s walk the camera's height over the road varied 24%
    # along the walk instead of 130% and level's plane held 75% instead of 63%, but the road was 58 m2 instead of
    # 81, its 8 m coverage 21% instead of 29%, and SfM took 476 s instead of 220; laila kept its one real pothole
    # (7 calls either way); fox's centres 0.46% of the radius off COLMAP's instead of 0.39%
    global_from_mapper: bool = False
    # a camera on a car or in a hand keeps its height over the road it sees (`road_height`); one under that road,
    # or over it but more than this fraction off the drive's median height, is off the drive: SfM lost the track
    # there, and the keyframe is left out like one BA threw away (0 = off, for scenes that are no road). The real
    # 40 s walk: 0.75-1.27 of the median up to keyframe 118, then 0.61, 0.44, 0.01, 2.5-3.0 under its road and
    # 1.4-2.4 over it to the end; at 0.4 keyframe 119 stayed and its depths still folded the road 0.1 m down past
    # 17.5 m (a '123 mm, 5 m2 pothole'), at 0.3 keyframes 119-143 are out and the fold is gone. The rendered
    # drives and laila's stills: 0.94-1.06, none out
    max_height_change: float = 0.3
    # when the incremental mapper (its lens estimated) puts keyframes off the road and keeps less than
    # stitch_below of them on it in its model, global SfM from its lens maps the drive again, and is kept where
    # it holds more keyframes on the road in one model (a few keyframes off are not worth a second SfM). The
    # real 40 s walk: the mapper lost the track over the pools at its end (119 of 144 on the road); global SfM
    # held 141 (3 off), its last pothole, a 3 m2 water-filled trench, reported, in 546 s of SfM instead of 267
    remap_lost_track: bool = True
    # ... and the keyframes the mapper lost are taken from global SfM's model into the mapper's, each run of them
    # moved by the similarity of the `stitch_common` keyframes both models hold nearest to it, where that leaves
    # those keyframes' centres within `stitch_max_residual` keyframe spacings (RMS) of the mapper's: global SfM's
    # model can bend where the mapper's does not (the real walk: its first 45 keyframes rose from 1.2 to 6.3 m
    # over the road, flat in the mapper's; their road lay off the levelled drive and went uncovered). The walk's
    # lost keyframes 119-143 fit at 0.44 spacings (7 cm) with 20, 0.59 with 10, 0.32 with 40; stitched, 143 of
    # its 144 keyframes in one model and 29% of the road within 8 m covered (global SfM's model: 141, 22%)
    stitch_common: int = 20
    stitch_max_residual: float = 1.0
    # without intrinsics, a known mounting pitch gives the focal length: the road's horizon lies f * tan(pitch)
    # above the picture's centre, and that row is what SfM measures at any focal (on the rendered 10 s drive,
    # global SfM held at focals of 200 to 768 px put it 133.7 +- 0.1 px up). Global SfM at COLMAP's prior focal
    # measures it, then maps again at the focal it gives. Below `focal_from_pitch_min_deg` of pitch one degree of
    # error would move the focal by more than 20%, and the mapper estimates the lens instead
    focal_from_pitch: bool = True
    focal_from_pitch_min_deg: float = 5.0
    focal_from_pitch_rounds: int = 2  # mappings at most, of the focal from the pitch or from the height
    # without intrinsics and a pitch that gives the focal (a level dash cam), a known camera height and GNSS give
    # it: SfM at a wrong focal f' stretches the scene across the view by f / f' and leaves it along the view, so
    # with the path scaled to GNSS's the camera stands f / f' times its height over the road (rendered 6 s drive
    # at -3 degrees of pitch, true 457 px: global SfM at the prior 768 px put it 0.905 m over the road for 1.5,
    # hence 463 px; the mapper estimated 199 px, 3.44 m, hence 456 px; the 10 s drive: 445 px, -2.6%, the height
    # SfM sees over the road 2.7% low at the true focal). Needs 10 m of GNSS path
    focal_from_height: bool = True
    focal_from_height_min_path_m: float = 10.0
    pitch_check_deg: float = 3.0  # warn when the known intrinsics see the camera pitched this much off drive.json's


def _set_option(options, key: str, value) -> None:
    """Set a (dotted) pycolmap option, with a one-line error for a wrong name."""
    *parents, name = key.split(".")
    obj = options
    try:
        for part in parents:
            obj = getattr(obj, part)
        setattr(obj, name, type(getattr(obj, name))(value))
    except (AttributeError, TypeError, ValueError) as exc:
        raise StageError(f"sfm: bad mapper option {key}={value!r} ({exc})") from None


def _write_gnss_priors(db: Path, rows: list[dict], sigma_m: float) -> int:
    """Keyframe GNSS positions (east, north, up) as COLMAP pose priors; returns how many were written."""
    import pycolmap

    located = {r["image"]: r for r in rows if r.get("east_m") is not None}
    if len(located) < 3:
        return 0
    database = pycolmap.Database.open(str(db))
    n = 0
    try:
        for image in database.read_all_images():
            r = located.get(image.name)
            if r is None:
                continue
            prior = pycolmap.PosePrior()
            prior.corr_data_id = image.data_id
            prior.position = np.array([r["east_m"], r["north_m"], r.get("up_m") or 0.0])
            prior.position_covariance = np.diag([sigma_m ** 2, sigma_m ** 2, (2 * sigma_m) ** 2])
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            database.write_pose_prior(prior)
            n += 1
    finally:
        database.close()
    return n


@contextlib.contextmanager
def _silenced_stderr():
    """pycolmap.triangulate_points logs at INFO whatever minloglevel says: drop its stderr (fd 2) meanwhile."""
    sys.stderr.flush()
    saved = os.dup(2)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _mount_height(meta: dict, params: SfmParams) -> float | None:
    height = params.camera_height_m or (meta.get("drive") or {}).get("camera_height_m")
    return float(height) if height else None


def _mount_pitch(meta: dict, params: SfmParams) -> float | None:
    if params.camera_pitch_deg is not None:
        return float(params.camera_pitch_deg)
    pitch = (meta.get("drive") or {}).get("camera_pitch_deg")
    return None if pitch is None else float(pitch)


def initial_poses(rows: list[dict], pitch_deg: float, window: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Image name -> (R_cw, t_cw) from GNSS (east, north, up) and the mounting pitch, no roll.

    Positions and heading come from a local straight-line fit over +-window keyframes, so metre-level
    GNSS noise does not turn into heading errors of tens of degrees between close keyframes.
    """
    located = [r for r in rows if r.get("east_m") is not None]
    P = np.array([[r["east_m"], r["north_m"], r.get("up_m") or 0.0] for r in located])
    pitch = np.radians(pitch_deg)
    out = {}
    for i, r in enumerate(located):
        lo, hi = max(i - window, 0), min(i + window + 1, len(P))
        k = np.arange(lo, hi) - i
        (pos, vel), *_ = np.linalg.lstsq(np.column_stack([np.ones(len(k)), k]), P[lo:hi], rcond=None)
        heading = np.arctan2(vel[1], vel[0])
        f = np.array([np.cos(heading), np.sin(heading), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        z = np.cos(pitch) * f + np.sin(pitch) * up
        y = np.sin(pitch) * f - np.cos(pitch) * up
        R_cw = np.vstack([np.cross(y, z), y, z])
        out[r["image"]] = (R_cw, -R_cw @ pos)
    return out


def gnss_initialised_model(db: Path, image_root: Path, rows: list[dict], pitch_deg: float, work: Path,
                           params: SfmParams, progress=None):
    """Triangulate the matches from GNSS/mount initial poses, then alternate robust BA, pruning, re-triangulation."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    poses = initial_poses(rows, pitch_deg, params.gnss_window)
    rec = pycolmap.Reconstruction()
    database = pycolmap.Database.open(str(db))
    try:
        for cam in database.read_all_cameras():
            rec.add_camera_with_trivial_rig(cam)
        for image in database.read_all_images():
            if image.name in poses:
                R, t = poses[image.name]
                rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(
                    pycolmap.Rotation3d(Rotation.from_matrix(R).as_quat()), t))
    finally:
        database.close()
    work.mkdir(parents=True, exist_ok=True)
    with _silenced_stderr():
        rec = pycolmap.triangulate_points(rec, db, image_root, work)
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = ba.refine_extra_params = ba.refine_sensor_from_rig = False
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    for round_ in range(params.ba_rounds + 1):
        if progress is not None:
            progress.update("sfm: bundle adjustment rounds", round_, params.ba_rounds)
        rec.update_point_3d_errors()
        limit = 8.0 if round_ == 0 else 4.0
        for pid in [pid for pid, p in rec.points3D.items() if not 0 <= p.error <= limit or p.track.length() < 2
                    or not np.isfinite(p.xyz).all()]:
            rec.delete_point3D(pid)
        if round_ == params.ba_rounds:  # a last prune: the final BA can throw a weak point far off (or to inf)
            break
        with _silenced_stderr():
            pycolmap.bundle_adjustment(rec, ba)
            if round_ < params.ba_rounds - 1:
                rec = pycolmap.triangulate_points(rec, db, image_root, work)
    rec.extract_colors_for_all_images(str(image_root))
    return rec


def known_intrinsics(meta: dict, focal_px: float = 0.0) -> dict | None:
    """fx, fy, cx, cy of the keyframes: `focal_px` with the principal point at the centre, else the drive's
    intrinsics (of the decoded frame, moved by the crop ingest made), else None. A bare focal length says
    nothing of the lens's distortion, so SfM still estimates k1 there ("radial"); a drive's intrinsics are a
    calibrated pinhole. (Held at k1 = 0, the real walk given its mapper's own 531 px mapped 42 m2 of road with 7
    potholes, three of them 147-362 mm deep, against 81 m2 with k1 estimated: k1 -0.08.)"""
    if focal_px > 0:
        return {"fx": float(focal_px), "fy": float(focal_px), "cx": meta["width"] / 2, "cy": meta["height"] / 2,
                "radial": True}
    intr = (meta.get("drive") or {}).get("intrinsics")
    if intr and all(k in intr for k in ("fx", "fy", "cx", "cy")):
        x0, y0 = (meta.get("crop") or (0, 0))[:2]
        return {"fx": float(intr["fx"]), "fy": float(intr["fy"]), "cx": float(intr["cx"]) - x0,
                "cy": float(intr["cy"]) - y0}
    return None


def _quiet_colmap() -> None:
    import pycolmap

    pycolmap.logging.minloglevel = int(pycolmap.logging.Level.ERROR)
    pycolmap.logging.stderrthreshold = int(pycolmap.logging.Level.ERROR)


def sfm(io: StageIO, params: SfmParams) -> None:
    """Reconstruct keyframe poses and a sparse cloud; write cameras.parquet and sparse.las."""
    _quiet_colmap()
    frames_path = io.input("frames")
    rows = read_rows(frames_path)
    meta = table_meta(frames_path)
    if len(rows) < 2:
        raise StageError(f"{frames_path}: SfM needs at least 2 keyframes, got {len(rows)}")
    image_root = frames_path.parent
    names = [r["image"] for r in rows]
    intr = known_intrinsics(meta, params.focal_px) if params.use_known_intrinsics else None
    mask = image_root / meta["mask"] if meta.get("mask") else None

    work = Path(tempfile.mkdtemp(prefix="sfm_"))
    try:
        db = work / "database.db"
        io.progress.update("sfm: features and matching", 0, 2)
        _extract_features(db, image_root, names, intr, params, mask)
        io.progress.update("sfm: features and matching", 1, 2)
        n_priors = _write_gnss_priors(db, rows, params.gnss_prior_sigma_m) if params.gnss_prior_sigma_m > 0 else 0
        _match_sequential(db, params)
        io.progress.update("sfm: features and matching", 2, 2)
        options = _mapper_options(params, intr, n_priors, len(names))
        pitch, height = _mount_pitch(meta, params), _mount_height(meta, params)
        pose_init = _pose_init(params, intr, pitch, height, rows)
        models, mapping, lens_model = _map(pose_init, db, image_root, rows, intr, pitch, height, options, work,
                                           params, io.progress)
        if not models:
            raise StageError(f"SfM could not reconstruct any model from {len(names)} keyframes "
                             "(too little texture or overlap?)")
        judged = _on_the_road(models, rows, params)
        if params.remap_lost_track and lens_model is not None and not mapping.endswith("+global"):
            judged, mapping = _remap_lost_track(judged, mapping, lens_model, db, image_root, rows, work, params, io)
        ordered, cam_rows, sparse, off = judged
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if params.max_height_change > 0:
        io.metric("off_road_keyframes", len(off))
        if off:
            io.warn(f"sfm: {len(off)} registered keyframe(s) put the camera at a height over the road it sees "
                    f"more than {100 * params.max_height_change:.0f}% off the drive's median (SfM lost the track: "
                    f"keyframes {_ranges(off)}); left out")
    _write_outputs(io, ordered, cam_rows, sparse, pose_init, intr, meta, frames_path, len(names))
    io.metric("mapping", mapping)
    if lens_model is not None:  # the mapper estimated the lens: how well the images pin it
        lens = lens_uncertainty(lens_model)
        for key, value in lens.items():
            io.metric(key, value)
        spread = f", formal 1-sigma {lens['focal_px_std']:.1f} px" if lens else ""
        io.warn(f"sfm: no intrinsics given: the focal length was estimated at {_lens(lens_model).params[0]:.0f} px"
                f"{spread}; a camera that drives straight on cannot pin it (a rendered drive's came out 138 +- 2 px for "
                "a true 457), and depths are only as true as it: pass --focal-px F (or drive.json intrinsics) where it "
                "is known")
    focal = _lens(ordered[0]).mean_focal_length()
    seen_pitch = float(np.degrees(np.arctan2(horizon_row_offset(ordered[0]), focal)))
    io.metric("camera_pitch_to_road_deg", seen_pitch)  # as SfM sees it, at its focal (negative looks down)
    if intr and not intr.get("radial") and pitch is not None and abs(seen_pitch - pitch) > params.pitch_check_deg:
        io.warn(f"sfm: the camera pitch given is {pitch:g} degrees but SfM sees the camera pitched {seen_pitch:.1f} "
                "degrees to the road at the drive's intrinsics: check the mounting (or the intrinsics)")
    if mapping.endswith("pitch_focal"):
        per_degree = np.radians(1.0) / abs(np.sin(2 * np.radians(pitch)) / 2)
        io.metric("focal_from_pitch_px", focal)
        io.warn(f"sfm: no intrinsics given: the focal length was set to {focal:.0f} px from the "
                f"camera pitch of {pitch:g} degrees (where SfM sees the road's horizon; at that focal it sees the camera "
                f"pitched {seen_pitch:.1f}); each degree of error in "
                f"that pitch moves it by {100 * per_degree:.0f}%: pass --focal-px F where it is known")
    if mapping.endswith("height_focal"):
        io.metric("focal_from_height_px", focal)
        io.warn(f"sfm: no intrinsics given: the focal length was set to {focal:.0f} px from the camera height of "
                f"{height:g} m over the road and the GNSS path (the height SfM sees grows with the focal it holds); "
                "each 1% of error in that height moves it by 1%: pass --focal-px F where it is known")
    if mapping == "global_assumed_focal":
        io.warn(f"sfm: the incremental mapper did not hold the drive in one model; mapped it whole by global SfM at an "
                f"assumed focal length of {focal:.0f} px (1.2 x the picture's larger side): pass --focal-px F (or "
                "drive.json intrinsics) for true depths")


def _extract_features(db: Path, image_root: Path, names: list[str], intr: dict | None, params: SfmParams,
                      mask: Path | None = None) -> None:
    """SIFT on every keyframe into a new COLMAP database; one camera for the drive, fixed when `intr` is known;
    none where `mask` (ingest's static-overlay mask, 0 = overlay) is black."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    if mask is not None:
        reader.camera_mask_path = str(mask)
    if intr and intr.get("radial"):
        reader.camera_model = "SIMPLE_RADIAL"
        reader.camera_params = f"{intr['fx']},{intr['cx']},{intr['cy']},0"
    elif intr:
        reader.camera_model = "PINHOLE"
        reader.camera_params = f"{intr['fx']},{intr['fy']},{intr['cx']},{intr['cy']}"
    else:
        reader.camera_model = "SIMPLE_RADIAL"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = params.num_threads
    extraction.max_image_size = params.max_image_size
    extraction.sift.max_num_features = params.max_features
    extraction.sift.peak_threshold = params.peak_threshold
    extraction.sift.upright = params.upright_sift
    pycolmap.extract_features(db, image_root, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)


def _match_sequential(db: Path, params: SfmParams) -> None:
    """Match each keyframe with its `overlap` neighbours (plus loop closure with a vocabulary tree)."""
    import pycolmap

    _quiet_colmap()  # again: a global mapping before (verifying again at a new focal) turns COLMAP's log back on
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = params.num_threads
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = params.overlap
    pairing.num_threads = params.num_threads
    if params.vocab_tree_path:
        pairing.loop_detection = True
        pairing.vocab_tree_path = params.vocab_tree_path
    verification = pycolmap.TwoViewGeometryOptions()
    verification.max_H_inlier_ratio = params.max_h_inlier_ratio
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pairing,
                              verification_options=verification, device=pycolmap.Device.cpu)


def _mapper_options(params: SfmParams, intr: dict | None, n_priors: int, n_keyframes: int):
    """COLMAP's incremental mapper options from the params (checked even when the mapper is not run)."""
    import pycolmap

    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = params.num_threads
    options.random_seed = params.seed
    options.min_model_size = params.min_model_size
    options.extract_colors = True
    if n_priors >= 3:
        options.use_prior_position = True
        options.use_robust_loss_on_prior_position = True
    options.ba_refine_sensor_from_rig = False  # one camera: nothing to refine, and BA turns rank-deficient
    options.mapper.ba_global_ignore_redundant_points3D = 0 < params.ba_prune_points_from <= n_keyframes
    for key, value in params.mapper_options.items():
        _set_option(options, key, value)
    options.mapper.init_min_tri_angle = params.init_min_tri_angle
    options.mapper.init_min_num_inliers = params.init_min_inliers
    options.mapper.abs_pose_min_num_inliers = params.abs_pose_min_inliers
    if intr:
        options.ba_refine_focal_length = False
        options.ba_refine_extra_params = bool(intr.get("radial"))
        options.mapper.abs_pose_refine_focal_length = False
        options.mapper.abs_pose_refine_extra_params = False
    return options


def _pose_init(params: SfmParams, intr: dict | None, pitch: float | None, height: float | None,
               rows: list[dict]) -> str:
    """'gnss', 'global', 'pitch_focal', 'height_focal' or 'mapper': auto picks gnss when intrinsics, mounting pitch
    and 3+ GNSS fixes are known, else global when the intrinsics are, else pitch_focal when a steep enough pitch is,
    else height_focal when the camera height and GNSS are."""
    if params.pose_init == "auto":
        if intr and pitch is not None and _gnss_fixes(rows) >= 3:
            return "gnss"
        if intr:
            return "global"
        if pitch is not None and abs(pitch) >= params.focal_from_pitch_min_deg and params.focal_from_pitch:
            return "pitch_focal"
        return "height_focal" if height and _gnss_fixes(rows) >= 3 and params.focal_from_height else "mapper"
    return params.pose_init


def _gnss_fixes(rows: list[dict]) -> int:
    return sum(r.get("east_m") is not None for r in rows)


def _map(pose_init: str, db: Path, image_root: Path, rows: list[dict], intr: dict | None, pitch: float | None,
         height: float | None, options, work: Path, params: SfmParams, progress) -> tuple[dict, str, object]:
    """Models by index, how they were made, and the model whose lens the mapper estimated (or None): one
    GNSS-initialised model ('gnss'); what global SfM finds ('global'); models at the focal the pitch or the
    camera height gives ('gnss_pitch_focal', 'global_height_focal', ...); or what COLMAP's incremental mapper finds
    ('mapper'; 'relaxed' when mapped once more with relaxed registration because it split the drive), mapped again
    by global SfM from the mapper's lens ('mapper+global', 'relaxed+global'), or, if it is still split, by global
    SfM at the assumed focal ('global_assumed_focal')."""
    import pycolmap

    if pose_init == "gnss":
        if pitch is None or not intr:
            raise StageError("sfm: pose_init=gnss needs known intrinsics and camera_pitch_deg (drive.json or params)")
        return {0: gnss_initialised_model(db, image_root, rows, pitch, work / "tri", params, progress)}, "gnss", None
    if pose_init == "global":
        return _global_models(db, image_root, work / "global", params, progress, bool(intr and intr.get("radial"))), \
            "global", None
    if pose_init == "pitch_focal":
        if pitch is None or intr:
            raise StageError("sfm: pose_init=pitch_focal needs camera_pitch_deg (drive.json or params) and no intrinsics")
        found = _focal_measured_models(db, image_root, rows, lambda m: focal_from_pitch(m, pitch), "pitch_focal",
                                       pitch, work, params, progress)
        if found is not None:
            return (*found, None)
        pose_init = "mapper"  # the horizon is not where a camera looking down by `pitch` would see it
    if pose_init == "height_focal":
        if not height or intr or _gnss_fixes(rows) < 3:
            raise StageError("sfm: pose_init=height_focal needs the camera height (drive.json or params), GNSS and "
                             "no intrinsics")
        found = _focal_measured_models(db, image_root, rows, lambda m: focal_from_height(m, rows, height, params),
                                       "height_focal", pitch, work, params, progress)
        if found is not None:
            return (*found, None)
        pose_init = "mapper"  # too little GNSS path, or no road under the cameras to stand over
    if pose_init != "mapper":
        raise StageError(f"sfm: unknown pose_init {params.pose_init!r}; use auto, gnss, global, pitch_focal, "
                         "height_focal or mapper")
    done = [0]

    def next_image() -> None:
        done[0] = min(done[0] + 1, len(rows) - 1)
        progress.update("sfm: registering keyframes", done[0], len(rows))

    models = pycolmap.incremental_mapping(db, image_root, work / "sparse", options=options,
                                          next_image_callback=next_image)
    mapping = "mapper"
    progress.update("sfm: registering keyframes", len(rows), len(rows))
    if len(models) > 1 and _largest(models) < params.stitch_below * len(rows):
        done[0] = 0
        relaxed = pycolmap.incremental_mapping(db, image_root, work / "sparse_relaxed", options=relax(options),
                                               next_image_callback=next_image)
        progress.update("sfm: registering keyframes", len(rows), len(rows))
        if _largest(relaxed) > _largest(models):
            models, mapping = relaxed, "relaxed"
    estimated = None if intr else _largest_model(models)
    if estimated is not None and params.global_from_mapper and _largest(models) >= params.stitch_below * len(rows):
        whole = _global_from_lens(estimated, db, image_root, work / "global", params, progress)
        if _largest(whole) >= _largest(models):
            return whole, mapping + "+global", estimated
    if _largest(models) < params.stitch_below * len(rows):
        # one model is better than pieces, but a forward drive under-determines the focal length: the rendered
        # 10 s drive without intrinsics, mapped plainly, split (the largest piece 44 of 98 keyframes, focal 178 px
        # for 457); global SfM at the prior focal (768 px) held all 98, its path 0.21% off, but its road is
        # distorted (scale 61% off, road height RMS 0.9 m: no true pothole found), hence the warning. (On that
        # drive the relaxed pass already holds all 98, at a focal of 138 px: scale 46% off, no true pothole.)
        whole = _global_models(db, image_root, work / "global", params, progress)
        if _largest(whole) > _largest(models):
            return whole, "global_assumed_focal", None
    return models, mapping, estimated


def _focal_measured_models(db: Path, image_root: Path, rows: list[dict], measure, how: str, pitch: float | None,
                           work: Path, params: SfmParams, progress) -> tuple[dict, str] | None:
    """Models mapped at the focal length `measure` (a model -> px, or None) gives, and how ('gnss_' + `how` where
    the drive has GNSS and a pitch, else 'global_' + `how`); None when it gives none. It is measured at COLMAP's
    prior focal with k1 held at 0, then again at the focal it gave, until the two agree within 1%
    (`focal_from_pitch_rounds` mappings at most): a lens with distortion moves the horizon's row a little with
    the focal (the real walk, pitch -27.7 as seen at 531 px: 483 px, then 506)."""
    models = _global_models(db, image_root, work / "global_prior", params, progress)
    used = None
    mapping = ("gnss_" if pitch is not None and _gnss_fixes(rows) >= 3 else "global_") + how
    for round_ in range(params.focal_from_pitch_rounds):
        focal = measure(_largest_model(models)) if models else None
        if focal is None or (used is not None and abs(focal - used) <= 0.01 * used):
            break
        _set_lens(db, focal)
        progress.update(f"sfm: pairs verified again at {focal:.0f} px", 0, 1)
        _match_sequential(db, params)  # calibrated now (essential matrices)
        progress.update(f"sfm: pairs verified again at {focal:.0f} px", 1, 1)
        if mapping.startswith("gnss_"):  # as if the focal were known
            models = {0: gnss_initialised_model(db, image_root, rows, pitch, work / f"tri{round_}", params, progress)}
        else:
            models = _global_models(db, image_root, work / f"global{round_}", params, progress, refine_k1=True)
        used = focal
    return None if used is None else (models, mapping)


def focal_from_height(model, rows: list[dict], height_m: float, params: SfmParams) -> float | None:
    """The focal length (px) at which `model`, its path scaled to the GNSS fixes of `rows`, puts its cameras
    `height_m` over the road they see (see SfmParams.focal_from_height); None with under
    focal_from_height_min_path_m of GNSS path or no road height."""
    from stages.geometry.transform import umeyama

    fixes = {r["keyframe"]: r for r in rows if r.get("east_m") is not None}
    # without the cameras BA threw off the drive: one of 45 pulled the rendered level drive's scale 3% off
    cams = [c for c in _pruned_camera_rows([model], rows, params.abs_pose_min_inliers) if c["keyframe"] in fixes]
    if len(cams) < 3:
        return None
    gnss = np.array([[fixes[c["keyframe"]].get(k) or 0.0 for k in ("east_m", "north_m", "up_m")] for c in cams])
    if np.linalg.norm(np.ptp(gnss[:, :2], axis=0)) < params.focal_from_height_min_path_m:
        return None
    scale, _, _ = umeyama(np.array([[c["cx"], c["cy"], c["cz"]] for c in cams]), gnss, with_scale=True)
    points = _sparse_cloud([model]).xyz
    heights = np.array([road_height(c, points)[0] for c in cams])
    heights = heights[np.isfinite(heights) & (heights > 0)]
    if len(heights) < 3:
        return None
    return float(_lens(model).mean_focal_length() * scale * np.median(heights) / height_m)


def _lens(model):
    """A model's camera: one for the whole drive (CameraMode.SINGLE)."""
    return next(iter(model.cameras.values()))


def _set_lens(db: Path, lens) -> None:
    """The database's camera set to `lens`: its parameters (same model), or a focal length (the others kept) as a
    prior, its pairs' two-view geometries cleared to be verified again with it: global SfM at the focal from the
    pitch, from pairs verified uncalibrated (fundamental matrices), registered 93 of the rendered drive's 97
    keyframes; verified again, all 97, its centres 0.036% of the path off the truth (0.032% with --focal-px)."""
    import pycolmap

    prior = np.isscalar(lens)  # a focal length: two-view geometry and global SfM take it as calibrated
    database = pycolmap.Database.open(str(db))
    try:
        for stored in database.read_all_cameras():
            if prior:
                stored.focal_length, stored.has_prior_focal_length = float(lens), True
            else:
                stored.params = lens
            database.update_camera(stored)
        if prior:
            database.clear_two_view_geometries()
    finally:
        database.close()


def _global_from_lens(lens_model, db: Path, image_root: Path, out: Path, params: SfmParams, progress) -> dict:
    """Global SfM with the lens the incremental mapper estimated (`lens_model`'s camera): focal held, k1 refined."""
    _set_lens(db, _lens(lens_model).params)
    return _global_models(db, image_root, out, params, progress, refine_k1=True)


def _global_models(db: Path, image_root: Path, out: Path, params: SfmParams, progress,
                   refine_k1: bool = False) -> dict:
    """pycolmap's global SfM (GLOMAP) on the matched keyframes. The focal length is held as the database has it,
    the known one or COLMAP's prior (1.2 x the larger image side): refined from that prior, the rendered drive's
    focal went to 1242 px for 457 and its path 2.2% off; k1 is refined when `refine_k1` (a bare focal length)."""
    import pycolmap

    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = params.num_threads
    options.random_seed = params.seed
    options.min_model_size = params.min_model_size
    options.mapper.bundle_adjustment.refine_focal_length = False
    options.mapper.bundle_adjustment.refine_extra_params = refine_k1
    out.mkdir(parents=True, exist_ok=True)
    progress.update("sfm: global mapping", 0, 1)
    models = pycolmap.global_mapping(db, image_root, out, options=options)
    progress.update("sfm: global mapping", 1, 1)
    return models


def horizon_row_offset(model) -> float:
    """Median over the cameras of how far below the principal point (pixels; negative: above) the road's horizon
    crosses the picture's centre column, the road's plane being the sparse points under each camera."""
    from stages.geometry.road_up import road_up_vectors

    images = sorted((im for im in model.images.values() if im.has_pose), key=lambda im: im.name)
    rotations = [im.cam_from_world().rotation.matrix() for im in images]
    centres = np.array([im.projection_center() for im in images])
    points = np.array([p.xyz for p in model.points3D.values()]).reshape(-1, 3)
    camera = _lens(model)
    offsets = []
    for R, up in zip(rotations, road_up_vectors(rotations, centres, points)):
        ahead = np.cross(up, R[0])  # along the road, in the plane of the camera's optical axis and image y
        ahead = ahead if ahead @ R[2] > 0 else -ahead
        offsets.append(camera.img_from_cam((R @ ahead)[None], check_cheirality=False)[0, 1] - camera.principal_point_y)
    return float(np.median(offsets))


def focal_from_pitch(model, pitch_deg: float) -> float | None:
    """The focal length (px) at which a camera pitched by `pitch_deg` to the road sees the road's horizon where
    `model` puts it; None when it is on the wrong side of the centre for that pitch."""
    focal = horizon_row_offset(model) / np.tan(np.radians(pitch_deg))
    return float(focal) if focal > 0 else None


def lens_uncertainty(model) -> dict:
    """1-sigma of the focal length (px) and k1 the mapper estimated, from bundle adjustment's covariance at the
    solution (residuals at the model's own reprojection noise). A formal figure: it says how well the images pin
    the lens given the poses, not how far a drive's geometry can mislead it (a forward drive's focal can be
    wrong by far more; see the README)."""
    import pycolmap

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_sensor_from_rig = False
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in model.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)  # unfixed, a 13-keyframe model gave no covariance
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(options, config, model)
    covariance = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), model, adjuster)
    camera = _lens(model)
    cov = None if covariance is None else covariance.get_other_params_cov(camera.params)
    if cov is None or cov.shape != (2, 2):  # SIMPLE_RADIAL refines f and k1 (the principal point is held)
        return {}
    sigma2 = (model.compute_mean_reprojection_error() / np.sqrt(np.pi / 2)) ** 2  # per axis, from the mean norm
    return {"focal_px_std": float(np.sqrt(cov[0, 0] * sigma2)), "k1_std": float(np.sqrt(cov[1, 1] * sigma2))}


def _largest_model(models):
    """The model with the most registered keyframes (None when there is none)."""
    return max(models.values(), key=lambda m: m.num_reg_images(), default=None)


def _largest(models) -> int:
    return _largest_model(models).num_reg_images() if models else 0


def relax(options):
    """Mapper options that register more of a split drive: half the absolute-pose inliers (at least 8) at a lower
    inlier ratio, more tries per image, and initial pairs with mostly forward motion (a road camera's)."""
    options.mapper.abs_pose_min_num_inliers = max(8, options.mapper.abs_pose_min_num_inliers // 2)
    options.mapper.abs_pose_min_inlier_ratio = 0.1
    options.mapper.max_reg_trials = 8
    options.mapper.init_max_forward_motion = 0.995
    options.mapper.init_min_tri_angle = max(1.0, options.mapper.init_min_tri_angle / 2)
    return options


def _on_the_road(models: dict, rows: list[dict], params: SfmParams) -> tuple[list, list[dict], Cloud, list[int]]:
    """The models largest first, their camera rows without the cameras off the drive (`_on_track`, and
    `over_the_road` unless max_height_change is 0), their sparse cloud, and the keyframes of model 0 off the road."""
    ordered = sorted(models.values(), key=lambda m: m.num_reg_images(), reverse=True)
    cam_rows = _pruned_camera_rows(ordered, rows, params.abs_pose_min_inliers)
    sparse = _sparse_cloud(ordered)
    if params.max_height_change <= 0:
        return ordered, cam_rows, sparse, []
    points = [sparse.xyz[sparse.extra["model"] == i] for i in range(len(ordered))]
    cam_rows, off = over_the_road(points, cam_rows, params.max_height_change)
    return ordered, cam_rows, sparse, off


def _in_model0(cam_rows: list[dict]) -> int:
    return sum(r["model"] == 0 for r in cam_rows)


def _remap_lost_track(judged: tuple, mapping: str, lens_model, db: Path, image_root: Path, rows: list[dict],
                      work: Path, params: SfmParams, io: StageIO) -> tuple[tuple, str]:
    """`_on_the_road`'s result and the mapping, or, where the incremental mapper lost the track (keyframes of its
    model off the road, less than stitch_below of them left on it), global SfM's from the mapper's lens when it
    holds more keyframes on the road in one model."""
    off, mapper = judged[3], _in_model0(judged[1])
    if not off or mapper >= params.stitch_below * len(rows):
        return judged, mapping
    again = _on_the_road(_global_from_lens(lens_model, db, image_root, work / "global_lost", params, io.progress),
                         rows, params)
    whole = _in_model0(again[1])
    io.metric("on_road_keyframes_mapper", mapper)
    io.metric("on_road_keyframes_global", whole)
    stitched = _stitched(judged, again, params)
    if stitched is not None:
        joined = _in_model0(stitched[1])
        io.metric("on_road_keyframes_stitched", joined)
        if joined > mapper:
            io.warn(f"sfm: the incremental mapper lost the track (keyframes {_ranges(off)} off the road); the "
                    f"keyframes it lost were taken from global SfM's model into its own: {joined} on the road "
                    f"in one model against its {mapper} (global SfM's alone: {whole})")
            return stitched, mapping + "+stitched"
    if whole <= mapper:
        return judged, mapping
    io.warn(f"sfm: the incremental mapper lost the track (keyframes {_ranges(off)} off the road); global SfM from "
            f"its lens held {whole} keyframes on the road in one model against its {mapper}, and is used")
    return again, mapping + "+global"


def _stitched(judged: tuple, again: tuple, params: SfmParams) -> tuple | None:
    """`_on_the_road`'s result for the mapper's model 0 with the keyframes it lost taken from global SfM's model 0
    (`again`), with the points those keyframes see, each run moved into the mapper's frame (SfmParams.stitch_common);
    None where the models share fewer than 5 keyframes or a run's similarity fits worse than stitch_max_residual."""
    ordered, rows, sparse, _ = judged
    mine = {r["keyframe"]: r for r in rows if r["model"] == 0}
    theirs = {r["keyframe"]: r for r in again[1] if r["model"] == 0}
    lost, common = sorted(set(theirs) - set(mine)), sorted(set(theirs) & set(mine))
    if not lost or len(common) < 5:
        return None
    centres = np.array([[mine[k][c] for c in ("cx", "cy", "cz")] for k in sorted(mine)])
    spacing = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1)))
    model = again[0][0]
    image_of = {image.name: image for image in model.images.values()}
    added_rows, added_points = [], []
    for run in _runs(lost):
        near = sorted(common, key=lambda k: min(abs(k - run[0]), abs(k - run[-1])))[:params.stitch_common]
        move, residual = _similarity([theirs[k] for k in near], [mine[k] for k in near])
        if residual > params.stitch_max_residual * spacing:
            return None
        added_rows += [_moved_row(theirs[k], move) for k in run]
        ids = {p.point3D_id for k in run for p in image_of[theirs[k]["image"]].get_observation_points2D()}
        added_points += [(0, model.points3D[i], move) for i in sorted(ids)]
    merged = sorted(rows + added_rows, key=lambda r: (r["model"], r["keyframe"]))
    joined = _concat(sparse, _points_cloud(added_points))
    points = [joined.xyz[joined.extra["model"] == i] for i in range(len(ordered))]
    kept, off = over_the_road(points, merged, params.max_height_change)
    return ordered, kept, joined, off


def _runs(keyframes: list[int]) -> list[list[int]]:
    """[[3], [7, 8, 9], [12]] for [3, 7, 8, 9, 12]."""
    runs: list[list[int]] = []
    for k in keyframes:
        if runs and k == runs[-1][-1] + 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    return runs


def _similarity(src: list[dict], dst: list[dict]) -> tuple[tuple[float, np.ndarray, np.ndarray], float]:
    """(s, R, t) taking the frame of the camera rows `src` to that of the same cameras' `dst`
    (x_dst = s R x_src + t: R the chordal mean of the cameras' rotations, then s and t from their centres),
    and the RMS of the centres' residual. Not umeyama on the centres: along a nearly straight track they
    leave the roll about it free."""
    Rs = [camera_matrices(r)[1] for r in src]
    Rd = [camera_matrices(r)[1] for r in dst]
    U, _, Vt = np.linalg.svd(sum(b.T @ a for a, b in zip(Rs, Rd)))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    cs = np.array([[r["cx"], r["cy"], r["cz"]] for r in src])
    cd = np.array([[r["cx"], r["cy"], r["cz"]] for r in dst])
    ms, md = cs.mean(0), cd.mean(0)
    s = float(np.sum((cd - md) * ((cs - ms) @ R.T)) / max(np.sum((cs - ms) ** 2), 1e-12))
    t = md - s * R @ ms
    return (s, R, t), float(np.sqrt(np.mean(np.sum((cd - (s * cs @ R.T + t)) ** 2, axis=1))))


def _moved_row(row: dict, move: tuple[float, np.ndarray, np.ndarray]) -> dict:
    """A camera row in the frame `move` takes its model to, as model 0."""
    from scipy.spatial.transform import Rotation

    s, R, t = move
    R_cw = camera_matrices(row)[1] @ R.T
    centre = s * R @ np.array([row["cx"], row["cy"], row["cz"]]) + t
    qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(R_cw).as_quat())
    tx, ty, tz = (float(v) for v in -R_cw @ centre)
    return {**row, "model": 0, "qw": qw, "qx": qx, "qy": qy, "qz": qz, "tx": tx, "ty": ty, "tz": tz,
            "cx": float(centre[0]), "cy": float(centre[1]), "cz": float(centre[2])}


def _pruned_camera_rows(ordered: list, rows: list[dict], min_points: int) -> list[dict]:
    """Camera rows of every model (0 = largest), without the cameras BA threw off the drive."""
    keyframe_of = {r["image"]: r["keyframe"] for r in rows}
    return [row for i, model in enumerate(ordered) for row in _on_track(_camera_rows(i, model, keyframe_of), min_points)]


def _write_outputs(io: StageIO, ordered: list, cam_rows: list[dict], sparse: Cloud, pose_init: str, intr: dict | None,
                   meta: dict, frames_path: Path, n_keyframes: int) -> None:
    """cameras.parquet and sparse.las, the metrics, and the camera path and sparse cloud for the recording."""
    registered = [sum(r["model"] == i for r in cam_rows) for i in range(len(ordered))]
    out_meta = {"n_models": len(ordered), "pose_init": pose_init, "registered_per_model": registered,
                "keyframes": n_keyframes, "intrinsics": "estimated" if not intr else "focal known" if intr.get("radial") else "known",
                "mean_reprojection_error_px": float(ordered[0].compute_mean_reprojection_error()),
                "width": meta.get("width"), "height": meta.get("height"), "frames": str(frames_path)}
    write_table(io.output("cameras", "cameras.parquet", kind="cameras"), cam_rows, meta=out_meta)
    write_las(io.output("sparse", "sparse.las", kind="pointcloud"), sparse)
    io.metric("keyframes", n_keyframes)
    io.metric("registered", registered[0])
    io.metric("registered_fraction", registered[0] / n_keyframes)
    io.metric("n_models", len(ordered))
    io.metric("pose_init", pose_init)
    io.metric("sparse_points", len(sparse))
    io.metric("mean_reprojection_error_px", out_meta["mean_reprojection_error_px"])
    model0 = [r for r in cam_rows if r["model"] == 0]
    if model0 and (not intr or intr.get("radial")):  # estimated (k1 at least): what SfM made of the lens
        io.metric("focal_px", model0[0]["fx"])
        io.metric("k1", model0[0]["k1"])
    if len(ordered) > 1:
        io.warn(f"SfM split into {len(ordered)} models ({registered}); model 0 (largest) is used downstream")
    centres = np.array([[r["cx"], r["cy"], r["cz"]] for r in cam_rows if r["model"] == 0])
    io.rec.frame("sfm")  # tied to the metric road frame by the scale stage
    io.rec.lines3d("sfm/camera/path", [centres])
    io.rec.points("sfm/cloud/sparse", sparse.xyz, sparse.rgb)


def _camera_rows(model_index: int, model, keyframe_of: dict) -> list[dict]:
    rows = []
    for image in model.images.values():
        if not image.has_pose:
            continue
        pose = image.cam_from_world()
        qx, qy, qz, qw = (float(v) for v in pose.rotation.quat)
        tx, ty, tz = (float(v) for v in pose.translation)
        centre = image.projection_center()
        cam = image.camera
        K = cam.calibration_matrix()
        extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
        rows.append({"model": model_index, "keyframe": int(keyframe_of[image.name]), "image": image.name,
                     "qw": qw, "qx": qx, "qy": qy, "qz": qz, "tx": tx, "ty": ty, "tz": tz,
                     "cx": float(centre[0]), "cy": float(centre[1]), "cz": float(centre[2]),
                     "camera_model": cam.model.name, "width": int(cam.width), "height": int(cam.height),
                     "fx": float(K[0, 0]), "fy": float(K[1, 1]), "ppx": float(K[0, 2]), "ppy": float(K[1, 2]),
                     "k1": extra[0] if extra else 0.0, "n_points": int(image.num_points3D)})
    return sorted(rows, key=lambda r: r["keyframe"])


def _on_track(rows: list[dict], min_points: int) -> list[dict]:
    """A model's cameras without those BA threw off the drive: too few observations to hold a pose, or
    a centre far from every other camera (a keyframe of a rendered drive once landed 150 m away, with the
    few points it still saw)."""
    rows = [r for r in rows if r["n_points"] >= min_points]
    if len(rows) < 3:
        return rows
    c = np.array([[r["cx"], r["cy"], r["cz"]] for r in rows])
    spacing = float(np.median(np.linalg.norm(np.diff(c, axis=0), axis=1)))
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    np.fill_diagonal(d, np.inf)
    return [r for r, nearest in zip(rows, d.min(1)) if nearest <= 10 * spacing]


def road_height(row: dict, xyz: np.ndarray, min_points: int = 100) -> tuple[float, float]:
    """(a camera's height over the road it sees, how far off that road is): the MSAC plane of the nearer half of
    the points `xyz` in the lower 60% of its picture (inliers within 2% of the median distance of those points),
    negative under it (the plane's up is the picture's), and that distance; NaNs with fewer than `min_points`."""
    from stages.geometry.msac import fit_plane

    K, R, t = camera_matrices(row)
    cam = xyz @ R.T + t
    uv = cam[:, :2] / np.maximum(cam[:, 2:3], 1e-9) * [K[0, 0], K[1, 1]] + K[:2, 2]
    seen = xyz[(cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < row["width"]) & (uv[:, 1] >= 0.4 * row["height"])
               & (uv[:, 1] < row["height"])]
    if len(seen) < min_points:
        return float("nan"), float("nan")
    centre = -R.T @ t
    d = np.linalg.norm(seen - centre, axis=1)
    reach = float(np.median(d))
    fit = fit_plane(seen[d <= reach], max_distance=0.02 * reach, seed=0)
    height = float(centre @ fit.normal + fit.d)  # the plane is n.x + d = 0; its up is the picture's
    return (height if fit.normal @ (R.T @ [0.0, -1.0, 0.0]) >= 0 else -height), reach


def over_the_road(points: list[np.ndarray], cam_rows: list[dict], max_change: float) -> tuple[list[dict], list[int]]:
    """The camera rows without those `off_the_road` of their model (`points`: each model's sparse points), and
    those keyframes of model 0 (the other models go unused downstream)."""
    off = {(i, k) for i, xyz in enumerate(points)
           for k in off_the_road([r for r in cam_rows if r["model"] == i], xyz, max_change)}
    return [r for r in cam_rows if (r["model"], r["keyframe"]) not in off], sorted(k for i, k in off if i == 0)


def off_the_road(rows: list[dict], xyz: np.ndarray, max_change: float) -> list[int]:
    """Keyframes of the camera rows under the road they see (`road_height` over the points `xyz`), or over it
    but off the rows' median height by more than `max_change` (see SfmParams.max_height_change). Over a road more
    than twice as far off as the rows' median, a camera is not judged too high: its near road may have no sparse
    points (the last keyframes of a rendered drive, whose near road no other keyframe saw: the plane of points
    8-30 m ahead, at '4 times the height'); too low, it is (the real walk's keyframe 121, at 1% of the height)."""
    heights, reach = np.array([road_height(r, xyz) for r in rows]).reshape(-1, 2).T
    if not (heights > 0).any():
        return []
    median = float(np.nanmedian(heights[heights > 0]))
    heights[(heights > median) & (reach > 2 * np.nanmedian(reach))] = np.nan
    return [r["keyframe"] for r, h in zip(rows, heights)
            if math.isfinite(h) and (h <= 0 or abs(h / median - 1) > max_change)]


def _ranges(keyframes: list[int]) -> str:
    """'3, 7-9, 12' for [3, 7, 8, 9, 12]."""
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else f"{r[0]}" for r in _runs(keyframes))


def _sparse_cloud(models: list) -> Cloud:
    return _points_cloud([(i, p, None) for i, model in enumerate(models) for p in model.points3D.values()])


def _points_cloud(points: list[tuple]) -> Cloud:
    """The sparse cloud of (model index, pycolmap Point3D, similarity (s, R, t) to move it by or None)."""
    xyz, rgb, err, track, model_ix = [], [], [], [], []
    for i, p, move in points:
        xyz.append(p.xyz if move is None else move[0] * move[1] @ p.xyz + move[2])
        rgb.append(p.color)
        err.append(p.error)
        track.append(p.track.length())
        model_ix.append(i)
    return Cloud(xyz=np.array(xyz).reshape(-1, 3), rgb=np.array(rgb, dtype=np.uint8).reshape(-1, 3),
                 extra={"reproj_error": np.array(err, np.float32), "track_length": np.array(track, np.uint16),
                        "model": np.array(model_ix, np.uint8)},
                 meta={"units": "sfm", "frame": "sfm", "note": "sparse SfM points, arbitrary similarity frame"})


def _concat(a: Cloud, b: Cloud) -> Cloud:
    return Cloud(xyz=np.vstack([a.xyz, b.xyz]), rgb=np.vstack([a.rgb, b.rgb]),
                 extra={k: np.concatenate([a.extra[k], b.extra[k]]) for k in a.extra}, meta=a.meta)


def read_cameras(path: Path, model: int = 0) -> list[dict]:
    """Camera rows of one SfM model, ordered by keyframe."""
    return [r for r in read_rows(path) if r["model"] == model]


def camera_matrices(row: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K, R_cw, t_cw) of a camera row: x_cam = R_cw @ x_world + t_cw."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_quat([row["qx"], row["qy"], row["qz"], row["qw"]]).as_matrix()
    K = np.array([[row["fx"], 0, row["ppx"]], [0, row["fy"], row["ppy"]], [0, 0, 1.0]])
    return K, R, np.array([row["tx"], row["ty"], row["tz"]])


STAGE = Stage(name="sfm", fn=sfm, params=SfmParams, inputs=("frames",), outputs=("cameras", "sparse"))

if __name__ == "__main__":
    raise SystemExit(stage_main(STAGE))
