"""Study 2 (traffic signs in 3D from stereo): generator truth, KITTI I/O, and each stage on generated scenes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from flows.signs import rln_samples
from stages.signs import rln, sign_eval, sign_refine, stereo_depth
from stages.signs.sign_detect import box_iou
from stages.signs.sign_geometry import (
    box_columns,
    box_corners,
    boxes_of,
    polygon_shape,
    project,
    reproject_box,
    sign_shape,
)
from stages.signs.stereo_depth import StereoDepthParams, disparity_to_depth, fill_holes, sgbm_disparity
from stages.synth.signs import SignSceneParams, make_sign_scenes, stereo_calib
from storage.kitti import (
    KittiError,
    KittiStereo,
    parse_calib,
    read_detections,
    read_labels,
    write_calib,
    write_detections,
)
from storage.runner import Session
from storage.stage import run_plain
from storage.tables import read_rows, write_table

ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(width=621, height=188, fx=360.77, supersample=1)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The nets here are tiny: on a shared CPU one thread is several times faster than two."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("signs") / "scenes"
    make_sign_scenes(SignSceneParams(n_frames=3, seed=3, max_range_m=25.0, lidar=True, **SMALL), out)
    return out


def test_generator_truth_matches_masks_and_labels(scenes):
    truth = read_rows(scenes / "signs_truth.parquet")
    assert len(truth) == 9 and {r["cls"] for r in truth} <= {"rectangle", "triangle", "circle", "octagon", "diamond"}
    for r in truth:
        labels = cv2.imread(str(scenes / "masks_2" / f"{r['frame']}.png"), cv2.IMREAD_UNCHANGED)
        ys, xs = np.nonzero(labels == r["sign_id"] + 1)
        mask_box = [xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5]
        assert np.allclose(mask_box, [r["u1"], r["v1"], r["u2"], r["v2"]], atol=1.0)
        assert 5.0 <= r["z"] <= 25.0 and abs(np.degrees(r["yaw"])) <= 40.0
    labels = read_labels(scenes / "label_2" / "000000.txt")
    first = [r for r in truth if r["frame"] == "000000"]
    for a, b in zip(labels, first):
        assert np.allclose([a[k] for k in "xyzwht"] + [a["yaw"]], [b[k] for k in "xyzwht"] + [b["yaw"]], atol=1e-3)


def test_generator_right_view_has_the_sign_plane_disparity(scenes):
    """A sign pixel's colour in the left image reappears in the right image shifted by fx*B/z of the plane."""
    ds = KittiStereo.open(scenes)
    calib = ds.calib("000000")
    r = min((r for r in read_rows(scenes / "signs_truth.parquet") if r["frame"] == "000000"), key=lambda r: r["z"])
    left, right = ds.image("000000", 2).astype(float), ds.image("000000", 3).astype(float)
    v, u = int(round((r["v1"] + r["v2"]) / 2)), int(round((r["u1"] + r["u2"]) / 2))
    patch = left[v - 2:v + 3, u - 3:u + 4]
    costs = [np.abs(right[v - 2:v + 3, u - 3 - d:u + 4 - d] - patch).sum() for d in range(0, 120)]
    expected = calib.fx * calib.baseline / r["z"]  # the plate centre is at depth z
    assert abs(int(np.argmin(costs)) - expected) <= 1.5


def test_calib_and_detection_files_round_trip(tmp_path, scenes):
    calib = KittiStereo.open(scenes).calib("000001")
    assert calib.baseline == pytest.approx(0.54) and calib.fx == pytest.approx(360.77)
    write_calib(tmp_path / "c.txt", calib)
    again = parse_calib(tmp_path / "c.txt")
    assert np.allclose(again.P3, calib.P3) and np.allclose(again.Tr_velo_to_cam, calib.Tr_velo_to_cam)
    rows = [{"frame": "000001", "u1": 1.0, "v1": 2.0, "u2": 30.5, "v2": 40.0, "cls": "circle", "score": 0.9}]
    for name in ("d.csv", "d.parquet"):
        write_detections(tmp_path / name, rows)
        assert read_detections(tmp_path / name) == rows
    (tmp_path / "bad.csv").write_text("frame,u1\n1,2\n")
    with pytest.raises(KittiError, match="missing column"):
        read_detections(tmp_path / "bad.csv")
    with pytest.raises(KittiError, match="P2"):
        (tmp_path / "broken.txt").write_text("P0: 1 2 3\n")
        parse_calib(tmp_path / "broken.txt")


def test_sgbm_depth_on_signs_within_a_few_percent(scenes):
    ds = KittiStereo.open(scenes)
    errs = []
    for r in read_rows(scenes / "signs_truth.parquet"):
        calib = ds.calib(r["frame"])
        disp, valid = sgbm_disparity(ds.image(r["frame"], 2), ds.image(r["frame"], 3), StereoDepthParams(num_disparities=64))
        depth = disparity_to_depth(fill_holes(disp, valid), calib)
        labels = cv2.imread(str(scenes / "masks_2" / f"{r['frame']}.png"), cv2.IMREAD_UNCHANGED)
        z = depth[(labels == r["sign_id"] + 1) & valid]
        if r["z"] < 15 and z.size > 20:
            errs.append(abs(np.median(z) - r["z"]) / r["z"])
    assert errs and np.median(errs) < 0.03


def test_fill_holes_takes_the_farther_neighbour():
    disp = np.array([[10.0, 0, 0, 20.0, 0]], np.float32)
    valid = disp > 0
    assert fill_holes(disp, valid).tolist() == [[10, 10, 10, 20, 20]]


def test_reprojection_error_is_the_mean_relative_edge_error():
    gt = np.array([[100.0, 50.0, 110.0, 70.0]])  # 10 px wide, 20 px high
    pred = gt + np.array([1.0, 2.0, 1.0, 0.0])  # left/right off by 1 px (10 %), top off by 2 px (10 %)
    assert sign_eval.reprojection_error(pred, gt)[0] == pytest.approx((10 + 10 + 10 + 0) / 4)


def test_torch_reprojection_and_giou():
    box = np.array([[1.0, -1.2, 12.0, 0.8, 0.6, 0.02, 0.4]])
    P = np.array([[700.0, 0, 600, 10], [0, 700, 180, 0], [0, 0, 1, 0]])
    got = rln.reproject_torch(torch.tensor(P)[None], torch.tensor(box))
    assert np.allclose(got.numpy(), reproject_box(P, box), atol=1e-9)
    a = torch.tensor([[0.0, 0, 10, 10], [0, 0, 10, 10]], requires_grad=True)
    b = torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30]])
    loss = rln.giou_loss(a, b)
    assert loss[0].item() == pytest.approx(0.0) and 1.0 < loss[1].item() < 2.0
    loss.sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_mirrored_training_samples_are_the_flipped_scene():
    """Flip augmentation: the x-mirrored box under the mirrored camera projects to the flipped image of the box."""
    P = np.array([[700.0, 0, 580, 30], [0, 700, 180, 2], [0, 0, 1, 0.01]])
    box = np.array([[1.5, -1.2, 12.0, 0.8, 0.6, 0.02, 0.4]])
    u1, v1, u2, v2 = reproject_box(P, box)[0]
    got = reproject_box(rln.mirror_camera(P, 1242), rln.mirror_boxes(box))[0]
    assert np.allclose(got, [1241 - u2, v1, 1241 - u1, v2], atol=1e-9)


def test_fine_sampling_around_signs_gives_the_finely_sampled_image_there(tmp_path):
    """sign_supersample: a 1x1 image with 4x4 windows around its signs has, around each sign, the very
    pixels of a whole 4x4 image (cheap training crops like the benchmark's)."""
    base = {**SMALL, "n_frames": 1, "seed": 5, "signs_per_frame": 4, "max_range_m": 30.0}
    make_sign_scenes(SignSceneParams(**{**base, "supersample": 4}), tmp_path / "fine")
    truth = make_sign_scenes(SignSceneParams(**base, sign_supersample=4), tmp_path / "windows")
    make_sign_scenes(SignSceneParams(**base), tmp_path / "coarse")
    img = {k: cv2.imread(str(tmp_path / k / "image_2" / "000000.png")).astype(int) for k in ("fine", "windows", "coarse")}
    for r in truth:
        u1, v1, u2, v2 = int(r["u1"]) - 2, int(r["v1"]) - 2, int(r["u2"]) + 3, int(r["v2"]) + 3
        assert np.array_equal(img["windows"][v1:v2, u1:u2], img["fine"][v1:v2, u1:u2])
        assert not np.array_equal(img["coarse"][v1:v2, u1:u2], img["fine"][v1:v2, u1:u2])


def test_mirrored_crops_are_the_flipped_crops(scenes, tmp_path):
    """Flip test-time averaging sees the same pixels mirrored: the crop of the mirrored box in the
    flipped image is the original crop flipped left to right, sample for sample."""
    truth = [r for r in read_rows(scenes / "signs_truth.parquet") if r["frame"] == "000000"]
    depth = run_plain(stereo_depth.STAGE, StereoDepthParams(frames="000000", num_disparities=64), {"stereo": scenes},
                      tmp_path / "d").outputs["depth"]
    boxes = boxes_of(truth) * np.array([1.01, 0.98, 1, 1.03, 0.97, 1, 1])  # off the pixel grid
    ds = KittiStereo.open(scenes)
    crops, _, _, _ = rln.build_inputs(ds, depth, truth, boxes)
    mirrored, _, _, _ = rln.build_inputs(ds, depth, truth, rln.mirror_boxes(boxes), mirror=True)
    assert torch.allclose(mirrored[:, :3], crops[:, :3].flip(-1), atol=1e-5)
    assert (mirrored[:, 3:] == crops[:, 3:].flip(-1)).float().mean() > 0.99  # nearest samples: ties may differ


def test_plane_refinement_recovers_yaw_despite_outliers():
    rng = np.random.default_rng(0)
    yaw = np.radians(25.0)
    box = np.array([0.5, -1.0, 15.0, 0.9, 0.9, 0.02, yaw])
    ax, an = np.array([np.cos(yaw), 0, -np.sin(yaw)]), np.array([np.sin(yaw), 0, np.cos(yaw)])
    a, b = rng.uniform(-0.45, 0.45, (2, 300))
    pts = box[:3] + a[:, None] * ax + b[:, None] * np.array([0, 1, 0]) + rng.normal(0, 0.01, (300, 1)) * an
    pole = np.stack([np.full(40, 0.5), np.linspace(-0.5, 1.6, 40), np.full(40, 15.05)], -1)
    background = rng.uniform([-2, -3, 30], [2, 1, 40], (30, 3))
    fit = sign_refine.sign_plane(np.vstack([pts, pole, background]), 0.04, 200, rng)
    assert fit is not None
    _, normal, inliers = fit
    assert abs(np.degrees(np.arctan2(normal[0], normal[2])) - 25.0) < 1.0
    assert inliers[:300].mean() > 0.95 and inliers[340:].mean() < 0.1  # the background is off the plane


def test_box_corners_follow_kitti_yaw_convention():
    corners = box_corners(np.array([0.0, 0, 10, 2.0, 1.0, 0.0, np.pi / 2]))
    assert np.allclose(np.ptp(corners[:, 2]), 2.0) and np.allclose(np.ptp(corners[:, 0]), 0.0, atol=1e-12)
    uv = project(np.hstack([np.eye(3), np.zeros((3, 1))]), np.array([[1.0, 2.0, 4.0]]))
    assert np.allclose(uv, [[0.25, 0.5]])


def test_flow_end_to_end_with_truth_boxes_and_lidar(scenes, tmp_path):
    """The whole flow with the truth's boxes as detections: masks tighten, depth and refinement hold up."""
    from flows.cli import main

    out = tmp_path / "out"
    code = main(["signs", str(scenes), "--out", str(out), "--detections", str(scenes / "label_2"),
                 "--gt", str(scenes / "signs_truth.parquet"), "--lidar"])
    assert code == 0
    rows = read_rows(out / "sign_boxes.parquet")
    summary = {r["step"]: r for r in read_rows(out / "eval.parquet")}
    assert len(rows) == 9 and set(summary) == {"init", "rln", "refined"}
    assert {"frame", "sign_id", "cls", "x", "y", "z", "w", "h", "t", "yaw", "reproj_error_init",
            "reproj_error_refined", "depth_m", "depth_spread_m", "refined_c7_z"} <= set(rows[0])
    assert summary["init"]["reproj_error_pct"] < 15.0
    assert np.median([100 * r["centre_err_init"] / r["gt_range_m"] for r in rows]) < 3.0  # stereo IQM depth
    assert summary["refined"]["centre_err_pct_range"] < 1.0 and summary["refined"]["yaw_err_deg"] < 3.0  # LiDAR plane
    assert summary["init"]["yaw_err_deg"] > 2 * summary["refined"]["yaw_err_deg"]
    assert len(list((out / "images").glob("*.png"))) == 3


def test_builtin_detector_finds_generated_signs(scenes, tmp_path):
    from stages.signs import sign_detect
    from storage.stage import run_plain

    io = run_plain(sign_detect.STAGE, sign_detect.SignDetectParams(), {"stereo": scenes}, tmp_path)
    dets = read_detections(io.outputs["detections"])
    truth = read_rows(scenes / "signs_truth.parquet")
    pairs = sign_eval.match(dets, truth, 0.5)
    assert len(pairs) / len(truth) >= 0.6 and len(pairs) / max(len(dets), 1) >= 0.6


def test_mask_tightens_a_loose_box(scenes, tmp_path):
    from stages.signs.sign_mask import SignMaskParams, clean_mask, grabcut_mask

    ds = KittiStereo.open(scenes)
    r = min(read_rows(scenes / "signs_truth.parquet"), key=lambda r: r["z"])
    gt = np.array([r["u1"], r["v1"], r["u2"], r["v2"]])
    size = np.tile(gt[2:] - gt[:2], 2)
    loose = gt + np.array([-0.2, -0.2, 0.2, 0.2]) * size
    mask, (x0, y0), s = grabcut_mask(ds.image(r["frame"], 2), loose, SignMaskParams())
    ys, xs = np.nonzero(clean_mask(mask))
    tight = np.array([x0 - 0.5 + xs.min() / s, y0 - 0.5 + ys.min() / s, x0 - 0.5 + (xs.max() + 1) / s,
                      y0 - 0.5 + (ys.max() + 1) / s])
    assert box_iou(tight, gt)[0, 0] > 0.9 > box_iou(loose, gt)[0, 0]
    assert sign_eval.reprojection_error(tight, gt)[0] < 3.0


def test_bad_input_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "flows.cli", "signs", str(tmp_path / "nope"), "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 1 and proc.stderr.strip().startswith("error:") and len(proc.stderr.strip().splitlines()) == 1


def test_rln_training_lowers_the_reprojection_error_and_its_checkpoint_runs(scenes, tmp_path):
    with Session.open(None, survey_id="t", flow="t") as session:
        group = rln_samples(session, scenes, scenes / "label_2")
    poisoned = tuple(t.clone() for t in group)
    poisoned[2][0, 2] = float("nan")  # a sign whose depth came out NaN must not turn the net into NaN
    torch.save([group, group, poisoned], tmp_path / "samples.pt")
    trained = run_plain(rln.TRAIN_STAGE, rln.RlnTrainParams(epochs=40, seed=0, device="cpu", passes=2, flip=False),
                        {"samples": tmp_path / "samples.pt"}, tmp_path / "rln")
    figures = trained.metrics
    assert trained.outputs["curve"].stat().st_size > 1000
    assert figures["train_reproj_error_rln_pct"] < figures["train_reproj_error_init_pct"]

    truth = read_rows(scenes / "signs_truth.parquet")
    calib = KittiStereo.open(scenes).calib("000000")
    init = [{"frame": r["frame"], "sign_id": str(r["sign_id"]), "cls": r["cls"],
             **{k: r[k] for k in ("u1", "v1", "u2", "v2")},
             **{k: float(v[0]) for k, v in box_columns("init_", boxes_of([r])[None, 0], calib.P2).items()}}
            for r in truth]
    write_table(tmp_path / "init.parquet", init)
    depth = run_plain(stereo_depth.STAGE, StereoDepthParams(num_disparities=64), {"stereo": scenes}, tmp_path / "d")
    io = run_plain(rln.STAGE, rln.RlnParams(), {"stereo": scenes, "depth": depth.outputs["depth"],
                                                "boxes": tmp_path / "init.parquet", "model": tmp_path / "rln" / "rln.pt"},
                   tmp_path / "out")
    out = read_rows(io.outputs["boxes"])
    assert len(out) == len(truth) and all(np.isfinite(r["rln_x"]) for r in out)
    assert any(abs(r["rln_w"] - r["init_w"]) > 1e-6 for r in out)  # the trained net does move boxes
    assert rln.load_rln(tmp_path / "rln" / "rln.pt").passes == 2  # the checkpoint's passes run by default
    once = run_plain(rln.STAGE, rln.RlnParams(passes=1), {"stereo": scenes, "depth": depth.outputs["depth"],
                                                          "boxes": tmp_path / "init.parquet",
                                                          "model": tmp_path / "rln" / "rln.pt"}, tmp_path / "once")
    first = boxes_of(read_rows(once.outputs["boxes"]), "rln_")
    assert not np.allclose(first, boxes_of(out, "rln_"))  # the second pass re-crops and corrects again
    net = rln.load_rln(tmp_path / "rln" / "rln.pt")
    assert not net.flip
    ds, depth_path, init_boxes = KittiStereo.open(scenes), depth.outputs["depth"], boxes_of(init, "init_")
    net.flip = True  # flip averaging: the mean of the corrections seen in the image and in its mirror image
    both = rln.predict(net, ds, depth_path, init, init_boxes)
    mirrored = rln.mirror_boxes(rln.apply_corrections(  # the net on the mirrored crops, mapped back by hand
        torch.from_numpy(rln.mirror_boxes(init_boxes)),
        net.model(*rln.build_inputs(ds, depth_path, init, rln.mirror_boxes(init_boxes), mirror=True)[:2]).double()
    ).detach().numpy())
    one = boxes_of(read_rows(once.outputs["boxes"]), "rln_")
    lin, size = [0, 1, 2, 5, 6], [3, 4]  # centre and yaw average; sizes (corrected in log) multiply
    assert np.allclose(both[:, lin], (one[:, lin] + mirrored[:, lin]) / 2, atol=1e-6)
    assert np.allclose(both[:, size], np.sqrt(one[:, size] * mirrored[:, size]), atol=1e-6)
    assert not np.allclose(both, one)


def test_learned_depth_net_trains_and_replaces_sgbm(scenes, tmp_path):
    from stages.signs.depth_net import train_depth_net

    torch.manual_seed(0)
    figures = train_depth_net([scenes], tmp_path / "depth.pt", epochs=8, crop=(64, 160))
    assert figures["loss_last"] < figures["loss_first"]
    io = run_plain(stereo_depth.STAGE, StereoDepthParams(frames="000000"),
                   {"stereo": scenes, "model": tmp_path / "depth.pt"}, tmp_path / "out")
    with np.load(io.outputs["depth"]) as z:
        disp = z["disp_000000"]
    assert disp.shape == (188, 621) and np.isfinite(disp).all() and (disp > 0).all()


@pytest.mark.parametrize("yaw_deg", [30.0, -30.0])
def test_shape_yaw_from_a_rendered_circle_sign(yaw_deg):
    """A circle sign turned 30 deg at 20 m: its mask's aspect gives |yaw| where disparity is weak, and a
    loose stereo guess (right side, wrong size) only picks the side."""
    from stages.signs.sign_mask import SignMaskParams, clean_mask, grabcut_mask, outline
    from stages.synth.signs import Patch, _background_patches, _Noise, render, stereo_calib

    rng = np.random.default_rng(1)
    calib = stereo_calib(SignSceneParams(width=320, height=160))
    yaw = np.radians(yaw_deg)
    centre = np.array([1.5, -1.2, 20.0])
    plate = Patch(centre, np.array([np.cos(yaw), 0, -np.sin(yaw)]), np.array([0.0, -1.0, 0.0]), 0.4, 0.4, "circle",
                  "sign", sign=0, colour=(245, 245, 245), border=(30, 30, 200), seed=3)
    img, labels, _ = render(_background_patches(rng, 1.65)[:4] + [plate], calib.P2, 320, 160, 4, _Noise(rng))
    ys, xs = np.nonzero(labels == 1)
    truth = np.array([xs.min() - 3, ys.min() - 3, xs.max() + 3, ys.max() + 3], float)
    mask, (x0, y0), s = grabcut_mask(img, truth, SignMaskParams())
    fine = clean_mask(mask)
    ys, xs = np.nonzero(fine)
    tight = (x0 - 0.5 + xs.min() / s, y0 - 0.5 + ys.min() / s, x0 - 0.5 + (xs.max() + 1) / s,
             y0 - 0.5 + (ys.max() + 1) / s)
    poly = (outline(fine, 0.02) + 0.5) / s - 0.5 + np.array([x0, y0])
    assert sign_shape("circle", poly, tight) == "circle" and polygon_shape(poly, tight) == "circle"
    p = sign_refine.SignRefineParams()
    guess = np.radians(np.sign(yaw_deg) * 10.0)  # stereo at 20 m: the side, not the size
    got, shape_only, sigma = sign_refine.combine_yaw(calib, tight, centre, "circle", guess, np.radians(20.0), p)
    assert abs(np.degrees(got) - yaw_deg) < 4.0 and np.degrees(sigma) < p.guard_sigma_deg
    bearing = np.degrees(np.arctan2(centre[0], centre[2]))  # foreshortening is relative to the line of sight
    assert abs(np.degrees(shape_only) - abs(yaw_deg - bearing)) < 4.0
    rect, _, _ = sign_refine.combine_yaw(calib, tight, centre, "circle", guess, np.radians(0.5), p)
    assert abs(np.degrees(rect) - np.degrees(guess)) < 1.0  # a confident plane fit outweighs the aspect
    # without a stereo side the aspect's two mirror solutions are equally good: the 1-sigma span covers
    # both, which is what trips the far-range guard
    _, _, both = sign_refine.combine_yaw(calib, tight, centre, "circle", 0.0, np.radians(1000.0), p)
    assert np.degrees(both) > abs(yaw_deg - bearing) > 20


@pytest.mark.parametrize("yaw_deg", [25.0, -25.0])
def test_rectangle_yaw_from_its_top_and_bottom_edges(yaw_deg):
    """A rectangular plate at 20 m turned 25 deg, where disparity says little: its top and bottom edges each
    point at the vanishing point of the plate's horizontal lines, and with a near-blind stereo term the
    two edges give the yaw within a few degrees (the bottom edge read on the flipped image must come
    back with its slope and row in the image's own orientation)."""
    from stages.synth.signs import Patch, _background_patches, _Noise, render

    rng = np.random.default_rng(2)
    calib = stereo_calib(SignSceneParams(width=480, height=200))
    yaw = np.radians(yaw_deg)
    centre = np.array([2.0, -1.6, 20.0])
    plate = Patch(centre, np.array([np.cos(yaw), 0, -np.sin(yaw)]), np.array([0.0, -1.0, 0.0]), 0.6, 0.4,
                  "rectangle", "sign", sign=0, colour=(160, 70, 10), border=(245, 245, 245), seed=3)
    img, labels, _ = render(_background_patches(rng, 1.65)[:4] + [plate], calib.P2, 480, 200, 4, _Noise(rng))
    ys, xs = np.nonzero(labels == 1)
    y0, x0 = ys.min(), xs.min()
    mask = labels[y0:ys.max() + 1, x0:xs.max() + 1] == 1
    p = sign_refine.SignRefineParams()
    edges = sign_refine.plate_edges(img, mask, (x0, y0), p.edge_px, bottom=True)
    assert len(edges) == 2
    for s, um, vm, sigma in edges:  # each edge on the line toward the vanishing point of its own row
        model = (vm - calib.cy) * np.sin(yaw) / ((um - calib.cx) * np.sin(yaw) + calib.fx * np.cos(yaw))
        assert abs(s - model) < max(3 * sigma, 0.004)
    top, bottom = edges
    assert bottom[2] > top[2] + 10  # the bottom edge lies below the top one in image rows
    blind = (float(sign_refine.upright_slope(calib, centre, 0.0)), 1.0)  # stereo: no information
    got, _, _ = sign_refine.combine_yaw(calib, None, centre, "rectangle", 0.0, np.radians(90.0), p, slope=blind,
                                        edges=edges)
    assert abs(np.degrees(got) - yaw_deg) < 4.0


def test_photometric_slope_of_a_rendered_rectangle_is_unbiased():
    """A rectangular plate at 22 m turned 21 deg: the photometric disparity slope across it within 0.1 px of
    the truth. Its vertical sides are where the slope is read, and on a plain ss x ss sampling grid their
    coverage is quantized to 1/ss px identically on every row, a bias of ~0.5 px across this plate (the
    generator's rotated grid puts the samples on ss^2 distinct columns)."""
    from stages.synth.signs import _FACE, _background_patches, _Noise, _sign_and_pole, render

    rng = np.random.default_rng(5)
    calib = stereo_calib(SignSceneParams(width=480, height=200))
    yaw, centre = np.radians(21.35), np.array([1.85, -1.6, 21.7])
    scene = _background_patches(rng, 1.65)[:4] + _sign_and_pole("rectangle", centre, 0.7, 0.7, yaw, 0.02, 1.65, 0,
                                                                *_FACE["rectangle"], 8)
    noise = _Noise(rng)
    left, labels, depth = render(scene, calib.P2, 480, 200, 4, noise)
    right, _, _ = render(scene, calib.P3, 480, 200, 4, noise)
    vs, us = np.nonzero(cv2.erode((labels == 1).astype(np.uint8), np.ones((3, 3), np.uint8)))
    truth = float(sign_refine.upright_slope(calib, centre, yaw))
    start = calib.fx * calib.baseline / depth[int(vs.mean()), int(us.mean())] + 0.2
    fit = stereo_depth.fit_disparity_plane(left, right, us, vs, (0.5 * truth, 0.0, start))
    assert abs(fit.a - truth) * np.ptp(us) < 0.1


def test_an_edge_at_odds_with_the_other_cues_is_left_out():
    """A rectangle at 25 m turned -25 deg whose top edge is bent 0.8 px across the plate (5 sigma) (a mask that cut a
    corner): the yaw follows the bottom edge and the stereo slope, and stays as certain as they make it."""
    calib = stereo_calib(SignSceneParams())
    p = sign_refine.SignRefineParams()
    yaw, centre = np.radians(-25.0), np.array([3.0, -1.2, 25.0])
    width_px = 0.6 * calib.fx / centre[2]

    def edge(v_off: float, bend_px: float) -> tuple[float, float, float, float]:
        um, vm = project(calib.P2, centre[None])[0] + [0.0, v_off]
        s = (vm - calib.cy) * np.sin(yaw) / ((um - calib.cx) * np.sin(yaw) + calib.fx * np.cos(yaw))
        return s + bend_px / width_px, um, vm, p.edge_px / width_px

    stereo = (float(sign_refine.upright_slope(calib, centre, yaw)), 0.2 / width_px)
    good, _, sigma_good = sign_refine.combine_yaw(calib, None, centre, "rectangle", 0.0, 1.0, p, slope=stereo,
                                                  edges=[edge(8.0, 0.0)])
    got, _, sigma = sign_refine.combine_yaw(calib, None, centre, "rectangle", 0.0, 1.0, p, slope=stereo,
                                            edges=[edge(-8.0, 0.8), edge(8.0, 0.0)])
    assert abs(np.degrees(got - yaw)) < 3.0 and abs(got - good) < np.radians(0.5)
    assert sigma < sigma_good + np.radians(0.5)


def test_far_range_guard_reads_the_fits_own_uncertainty():
    """Two upright planes at 25 deg: near, the disparity slope fixes the yaw; at 55 m a slope error of
    0.2 px across a 0.6 m sign leaves the yaw open, and the refined box falls back to facing the road."""
    calib = stereo_calib(SignSceneParams())
    p = sign_refine.SignRefineParams()
    yaw = np.radians(25.0)
    for z, guarded in ((10.0, False), (55.0, True)):
        centre = np.array([2.0, -1.0, z])
        u = np.arange(-0.3, 0.3, 0.01) * np.cos(yaw)
        pts = centre + np.stack([u, 0 * u, -u * np.tan(yaw)], -1)  # the plate's horizontal line
        uv = project(calib.P2, pts)
        d = calib.fx * calib.baseline / (pts[:, 2] + calib.t2[2])
        rows = np.arange(-8, 9)
        uvd = np.array([[a, b + r, dd] for (a, b), dd in zip(uv, d) for r in rows])
        uvd[:, 2] += np.random.default_rng(0).normal(0, 0.1, len(uvd))
        box2d = (uvd[:, 0].min(), uvd[:, 1].min(), uvd[:, 0].max(), uvd[:, 1].max())
        box, info = sign_refine.refine_box(calib, box2d, uvd, 0.5, p, np.random.default_rng(0), uvd=True,
                                           thickness=0.02, shape="rectangle", tight2d=box2d)
        assert info["yaw_guarded"] == guarded
        assert abs(np.degrees(box[6]) - (0.0 if guarded else 25.0)) < 5.0


def test_disparity_plane_fit_recovers_a_known_slope():
    """Photometric plane fit on an exactly warped pair (a smooth texture, d = a u + c): the slope to
    1e-4 from a start 0.5 px off; and on a rendered circle sign turned 30 deg at 10 m, SGBM-free."""
    rng = np.random.default_rng(0)
    k = 40
    freq, phase, amp = rng.uniform(0.05, 0.6, (k, 2)) * rng.choice([-1, 1], (k, 2)), rng.uniform(0, 6.3, k), \
        rng.uniform(5, 20, k)

    def texture(x, y):
        return 128 + sum(amp[i] * np.sin(freq[i, 0] * x + freq[i, 1] * y + phase[i]) for i in range(k))

    ys, xs = np.mgrid[0:120, 0:240].astype(float)
    a, c, uc = 0.01, 15.0, 119.5
    left = texture(xs, ys)
    right = texture((xs + c - a * uc) / (1 - a), ys)  # right(u - d(u)) = left(u)
    vv, uu = np.mgrid[40:80, 100:140]
    fit = stereo_depth.fit_disparity_plane(left, right, uu.ravel(), vv.ravel(), (0.0, 0.0, 14.5), blur_px=0.3)
    assert abs(fit.a - a) < 1e-4 and abs(fit.c - (c + a * (fit.uc - uc))) < 1e-3 and fit.sigma[0] < 1e-4

    from stages.signs.sign_refine import upright_slope
    from stages.synth.signs import Patch, _background_patches, _Noise, render, stereo_calib

    calib = stereo_calib(SignSceneParams(width=400, height=200))
    yaw, centre = np.radians(30.0), np.array([0.5, -0.4, 10.0])
    plate = Patch(centre, np.array([np.cos(yaw), 0, -np.sin(yaw)]), np.array([0.0, -1.0, 0.0]), 0.35, 0.35,
                  "circle", "sign", sign=0, colour=(245, 245, 245), border=(30, 30, 200), seed=3)
    scene = _background_patches(rng, 1.65)[:4] + [plate]
    noise = _Noise(rng)
    left, labels, depth = render(scene, calib.P2, 400, 200, 2, noise)
    right, _, _ = render(scene, calib.P3, 400, 200, 2, noise)
    vs, us = np.nonzero(cv2.erode((labels == 1).astype(np.uint8), np.ones((3, 3), np.uint8)))
    truth = float(upright_slope(calib, centre, yaw))
    start = calib.fx * calib.baseline / depth[int(vs.mean()), int(us.mean())] + 0.3
    fit = stereo_depth.fit_disparity_plane(left, right, us, vs, (0.0, 0.0, start), fit_b=False)
    assert abs(fit.a - truth) < 0.15 * truth  # the slope across the 50 px sign to a few hundredths of a pixel


def test_detection_figures_count_dontcare_regions_as_neither():
    labels = [{"frame": "0", "u1": 10, "v1": 10, "u2": 30, "v2": 40, "cls": "rectangle"},
              {"frame": "0", "u1": 100, "v1": 10, "u2": 140, "v2": 40, "cls": "dontcare"},
              {"frame": "1", "u1": 10, "v1": 10, "u2": 30, "v2": 40, "cls": "circle"}]
    pred = [{"frame": "0", "u1": 11, "v1": 10, "u2": 30, "v2": 41, "score": 0.9},  # hit
            {"frame": "0", "u1": 105, "v1": 15, "u2": 115, "v2": 25, "score": 0.9},  # inside dontcare
            {"frame": "0", "u1": 200, "v1": 15, "u2": 215, "v2": 25, "score": 0.9},  # false positive
            {"frame": "1", "u1": 25, "v1": 10, "u2": 45, "v2": 40, "score": 0.9}]  # IoU 0.14: FP, and a miss
    fig = sign_eval.detection_figures(pred, labels, 0.5)
    assert (fig["tp"], fig["fp"], fig["fn"], fig["ignored"]) == (1, 2, 1, 1)
    assert fig["precision"] == 1 / 3 and fig["recall"] == 0.5
    assert sign_eval.detection_figures(pred, labels, 0.5, min_score=0.95)["n_detections"] == 0


def test_colour_proposals_take_white_plates_with_a_coloured_strip_and_leave_the_sky():
    """A white direction plate with a blue strip under it, in front of trees below a blue sky."""
    from stages.signs.sign_detect import SignDetectParams, colour_proposals

    img = np.zeros((120, 200, 3), np.uint8)
    img[:50] = (235, 160, 90)  # saturated light-blue sky (BGR)
    img[50:] = (40, 90, 50)  # dark foliage
    img[60:90, 80:100] = 250  # white face
    img[90:95, 80:100] = (200, 60, 10)  # blue strip
    boxes = colour_proposals(img, SignDetectParams())
    best = box_iou(boxes, [[79.5, 59.5, 99.5, 94.5]]).max()
    assert best > 0.9
    assert not any(b[1] < 45 and b[3] - b[1] > 20 for b in boxes)  # no sky-sized proposal
