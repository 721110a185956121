"""The sign detectors: the default one (colour proposals + SignVerifier) finds real GTSDB signs with the
shipped weights, and a tiny verifier trained here finds drawn signs; SignNet's targets and decoding
agree and a tiny SignNet finds drawn signs; the `detect` pipeline on a plain folder of photos (cached,
recorded) and the stereo flow use them (the sign inventory: tests/test_sign_inventory.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from flows import pipelines
from flows.pipelines import DETECT
from stages.signs import sign_net, sign_verifier
from stages.signs.detect_images import image_files
from stages.signs.sign_detect import CLASSES, box_iou
from storage.runner import Session
from storage.stage import StageError
from storage.tables import read_rows

ROOT = Path(__file__).resolve().parents[1]
GTSDB = ROOT.parents[0] / "shared" / "data" / "gtsdb_train"
STEPS = 300


def _background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """A street-ish picture without signs: sky, a grey road, blurred noise and a few dark boxes."""
    img = np.zeros((h, w, 3), np.float32)
    img[: h // 2] = (200, 170, 140)
    img[h // 2:] = (110, 110, 110)
    img += cv2.GaussianBlur(rng.normal(0, 40, (h, w, 3)).astype(np.float32), (0, 0), 3)
    for _ in range(4):
        x, y = int(rng.integers(0, w - 40)), int(rng.integers(h // 3, h - 30))
        cv2.rectangle(img, (x, y), (x + int(rng.integers(20, 60)), y + int(rng.integers(10, 30))),
                      tuple(float(v) for v in rng.uniform(20, 90, 3)), -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _photo_with_signs(rng: np.random.Generator, h: int = 120, w: int = 200) -> tuple[np.ndarray, np.ndarray]:
    img = _background(rng, h, w)
    boxes = []
    for shape in ("rectangle", "circle"):
        for _ in range(10):
            b = sign_net.paste(img, rng, shape, float(rng.uniform(14, 22)))
            if b is not None and not any(sign_net._overlap(b, o) for o in boxes):
                boxes.append(b)
                break
    return img, np.array(boxes).reshape(-1, 4)


@pytest.fixture(scope="module")
def tiny_detector(tmp_path_factory) -> Path:
    """A SignNet trained for a few seconds on drawn signs pasted into generated backgrounds."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    backgrounds = [_background(rng, 120, 160) for _ in range(6)]
    sampler = sign_net.CropSampler(backgrounds, [np.zeros((0, 6))] * 6, size=64, paste_p=1.0, paste_px=(12, 24),
                                   scale=(0.8, 1.25))
    net = sign_net.SignNet(width=8)
    sign_net.fit(net, sampler, steps=STEPS, batch=8, lr=1e-2, rng=rng, log=lambda *_: None)
    path = tmp_path_factory.mktemp("detector") / "sign_net.pt"
    sign_net.save(net, path, {"figures": {"command": "test"}, "val_stems": []})
    return path


@pytest.fixture(scope="module")
def tiny_verifier(tmp_path_factory) -> Path:
    """A SignVerifier trained for a few seconds on the proposals of drawn signs in generated backgrounds."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    p = sign_verifier.VerifierParams()
    parts = []
    for _ in range(8):
        img, boxes = _photo_with_signs(rng)
        shapes = np.array([sign_verifier.CLASSES.index(s) for s in ("rectangle", "circle")][: len(boxes)])
        parts.append(sign_verifier.image_samples(img, boxes, shapes, np.full(len(boxes), -1), rng, p, n_neg=60))
    net = sign_verifier.SignVerifier(width=8)
    sign_verifier.fit(net, sign_verifier.Samples.cat(parts), epochs=6, batch=64, lr=1e-2, seed=0, log=lambda *_: None)
    path = tmp_path_factory.mktemp("verifier") / "sign_verifier.pt"
    sign_verifier.save(net, path, {"figures": {"command": "test"}, "val_stems": []})
    return path


def test_box_deltas_move_a_box_onto_its_target():
    boxes = np.array([[10.0, 20.0, 30.0, 50.0], [0.0, 0.0, 8.0, 8.0]])
    target = np.array([[12.0, 18.0, 36.0, 47.0], [1.0, -1.0, 6.0, 9.0]])
    np.testing.assert_allclose(sign_verifier.apply_deltas(boxes, sign_verifier.deltas(boxes, target)), target)


def test_proposals_cover_drawn_signs_and_stay_sign_sized():
    rng = np.random.default_rng(11)
    found = []
    for _ in range(5):
        img, boxes = _photo_with_signs(rng)
        props = sign_verifier.proposals(img)
        w, h = props[:, 2] - props[:, 0], props[:, 3] - props[:, 1]
        assert (np.minimum(w, h) >= 5).all() and (np.maximum(w, h) <= 0.5 * img.shape[0]).all()
        found += list(box_iou(boxes, props).max(1))
    assert np.mean(np.array(found) >= 0.5) >= 0.8, found


def _ap_on_drawn_photos(detect, photo=_photo_with_signs, n: int = 6) -> float:
    """Class-agnostic AP of `detect(img) -> boxes` on n photos with drawn signs it never saw (seed 7)."""
    rng = np.random.default_rng(7)
    truth, dets = {}, []
    for k in range(n):
        img, boxes = photo(rng)
        truth[str(k)] = boxes
        dets += [(str(k), d["score"], np.array([d["u1"], d["v1"], d["u2"], d["v2"]])) for d in detect(img)]
    return sign_net.average_precision(dets, truth)[0]


def test_tiny_verifier_finds_drawn_signs_in_unseen_photos(tiny_verifier):
    net, _, _ = sign_verifier.load(tiny_verifier, torch.device("cpu"))
    ap = _ap_on_drawn_photos(lambda img: sign_verifier.detect(net, img, sign_verifier.VerifierParams(min_score=0.05)))
    assert ap >= 0.5, ap


def test_a_higher_min_score_keeps_the_same_boxes(tiny_verifier):
    """Above a threshold, detection at it gives the boxes detection at 0.05 gives (the second look skipped
    where the first is too low to reach it)."""
    net, _, _ = sign_verifier.load(tiny_verifier, torch.device("cpu"))
    img, _ = _photo_with_signs(np.random.default_rng(3))
    low = sign_verifier.detect(net, img, sign_verifier.VerifierParams(min_score=0.05))
    t = float(np.median([d["score"] for d in low]))
    high = sign_verifier.detect(net, img, sign_verifier.VerifierParams(min_score=t))
    rows = lambda dets: np.array([[d[k] for k in ("u1", "v1", "u2", "v2", "score")] for d in dets])  # noqa: E731
    want = rows([d for d in low if d["score"] >= t])
    assert len(high) == len(want) > 0
    np.testing.assert_allclose(rows(high), want, atol=1e-5)  # batches of other sizes: float rounding


def test_detector_takes_the_verifiers_own_params_and_folds_batchnorm(tiny_verifier):
    from stages.signs.sign_detect import Detector, NetParams

    det = Detector(tiny_verifier)
    own = det.resolve(NetParams(min_score=0.2))
    assert (own.min_score, own.nms_iou, own.min_side_px) == (0.2, sign_verifier.VerifierParams.nms_iou,
                                                             sign_verifier.VerifierParams.min_side_px)
    assert det.resolve(NetParams(nms_iou=0.6, min_side_px=3.0)).nms_iou == 0.6
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in det.verifier.modules())
    net, _, _ = sign_verifier.load(tiny_verifier, torch.device("cpu"))
    x = torch.rand(5, 3, sign_verifier.CROP, sign_verifier.CROP) - 0.5
    with torch.inference_mode():
        for a, b in zip(net(x), det.verifier(x.contiguous(memory_format=torch.channels_last))):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


@pytest.mark.skipif(not (GTSDB / "gt.txt").is_file(), reason="no GTSDB sample in ../shared/data")
def test_shipped_detector_finds_real_signs_it_never_saw():
    """The shipped weights on three photos of their own GTSDB validation split (real signs, real boxes)."""
    from stages.signs.sign_detect import VERIFIER_WEIGHTS

    net, ckpt, proposer = sign_verifier.load(VERIFIER_WEIGHTS, torch.device("cpu"))
    _, boxes = sign_net.read_gtsdb(GTSDB)
    stems = [s for s in ckpt["val_stems"] if boxes.get(s)][:3]
    hits = 0
    for s in stems:
        gt = sign_verifier.gtsdb_truth(boxes[s])[0]
        dets = sign_verifier.detect(net, cv2.imread(str(GTSDB / "images" / f"{s}.jpg")), proposer=proposer)
        got = np.array([[d["u1"], d["v1"], d["u2"], d["v2"]] for d in dets]).reshape(-1, 4)
        hits += int((box_iou(gt, got).max(1) >= 0.5).sum()) if len(got) else 0
    assert hits >= 0.6 * sum(len(boxes[s]) for s in stems)


def test_targets_decode_back_to_their_boxes():
    boxes = [(10.5, 20.5, 40.5, 44.5, "circle", 2), (70.0, 8.0, 90.0, 38.0, "rectangle", -1)]
    heat, box, shape, cls, mask = sign_net.targets(boxes, 128)
    logit = torch.from_numpy(np.where(heat == 1, 5.0, -5.0).astype(np.float32))
    cls_logits = torch.zeros(len(sign_net.SHAPES) + len(sign_net.GTSDB_NAMES), 32, 32)
    for c in range(len(sign_net.SHAPES)):
        cls_logits[c] = torch.from_numpy((shape == c).astype(np.float32) * 9)
    dets = sign_net.decode(logit, torch.from_numpy(box), cls_logits, 0.5)
    got = np.array([[d["u1"], d["v1"], d["u2"], d["v2"]] for d in dets])
    want = np.array([b[:4] for b in boxes])
    assert box_iou(got, want).max(0).min() > 0.99
    assert sorted(d["shape"] for d in dets) == ["circle", "rectangle"]


def test_average_precision_counts_each_truth_once():
    truth = {"a": np.array([[0, 0, 10, 10.0]]), "b": np.array([[0, 0, 10, 10.0], [20, 20, 30, 30.0]])}
    dets = [("a", 0.9, np.array([0, 0, 10, 10.0])), ("a", 0.8, np.array([0, 0, 10, 10.0])),
            ("b", 0.7, np.array([20, 20, 30, 30.0]))]
    ap, precision, recall, _ = sign_net.average_precision(dets, truth)
    assert recall[-1] == pytest.approx(2 / 3) and precision[1] == pytest.approx(0.5)
    assert ap == pytest.approx(1 / 3 + 1 / 3 * 2 / 3)


def test_a_box_on_a_real_sign_the_truth_leaves_out_is_neither_found_nor_false():
    truth = {"a": np.array([[0, 0, 10, 10.0]])}
    dets = [("a", 0.9, np.array([40, 40, 50, 50.0])), ("a", 0.8, np.array([0, 0, 10, 10.0])),
            ("a", 0.7, np.array([80, 80, 90, 90.0]))]
    ap, precision, _, scores = sign_net.average_precision(dets, truth)
    assert ap == pytest.approx(0.5) and list(precision) == pytest.approx([0, 0.5, 1 / 3])
    ap, precision, _, scores = sign_net.average_precision(dets, truth, ignore={"a": np.array([[41, 40, 51, 50.0]])})
    assert ap == pytest.approx(1.0) and list(scores) == [0.8, 0.7] and list(precision) == pytest.approx([1, 0.5])


def test_unlabelled_signs_are_read_and_kept_out_of_the_background(tmp_path):
    csv = tmp_path / "more.csv"
    csv.write_text("# ours\nimage,u1,v1,u2,v2,shape\n00001.jpg,10,20,40,50,rectangle\n00001.jpg,100,20,130,50,unsure\n")
    rows = sign_net.read_unlabelled_signs(csv)["00001"]
    signs, shapes, unsure = sign_verifier.unlabelled_truth(rows)
    assert signs.tolist() == [[10, 20, 40, 50]] and shapes.tolist() == [CLASSES.index("rectangle")]
    assert unsure.tolist() == [[100, 20, 130, 50]]
    (tmp_path / "bad.csv").write_text("image,u1,v1,u2,v2,shape\n1.jpg,0,0,9,9,hexagon\n")
    with pytest.raises(ValueError, match="hexagon"):
        sign_net.read_unlabelled_signs(tmp_path / "bad.csv")
    img = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    p = sign_verifier.VerifierParams()

    def background(skip):
        """Background crops of the photo's proposals and 3000 random boxes (the same draws each call)."""
        return int((sign_verifier.image_samples(img, np.zeros((0, 4)), np.zeros(0, np.int64), np.zeros(0, np.int64),
                                                np.random.default_rng(1), p, n_neg=10**6, n_random=3000,
                                                skip=skip).shape == 0).sum())

    everywhere, beside_a_sign = background(None), background(np.array([[40, 40, 90, 90.0]]))
    assert 20 < everywhere - beside_a_sign < everywhere / 4  # the boxes on the 50 px sign only


def test_gtsdb_classes_map_to_categories_and_shapes():
    assert [sign_net.gtsdb_category(c) for c in (1, 11, 38, 14)] == ["prohibitory", "danger", "mandatory", "other"]
    assert [sign_net.gtsdb_shape(c) for c in (1, 13, 12, 14, 25)] == ["circle", "triangle", "diamond", "octagon",
                                                                       "triangle"]


def test_tiny_detector_finds_drawn_signs_in_unseen_photos(tiny_detector):
    net, _ = sign_net.load(tiny_detector, torch.device("cpu"))
    ap = _ap_on_drawn_photos(lambda img: sign_net.detect_image(net, img, 0.05))
    assert ap >= 0.5, ap


def test_detect_pipeline_on_a_photo_folder_is_cached_and_recorded(tiny_detector, tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "photos"
    folder.mkdir()
    boxes = {}
    for name in ("street_a", "street_b"):
        img, b = _photo_with_signs(rng)
        cv2.imwrite(str(folder / f"{name}.png"), img)
        boxes[name] = b
    (folder / "notes.txt").write_text("not an image")
    sources = {"images": folder, "detector_model": tiny_detector}
    for attempt in range(2):
        with Session.open(tmp_path / "store", survey_id="photos", flow="detect") as session:
            res = pipelines.run(session, DETECT, sources, {"detect_images": {"min_score": "0.2"}})["detect_images"]
            statuses = [r.status for r in session.results]
        rows = read_rows(res.outputs["detections"].path)
        if attempt == 0:
            first = rows
    assert statuses == ["cached"]
    assert rows == first
    assert {r["frame"] for r in rows} <= {"street_a", "street_b"}
    assert sorted(p.name for p in res.outputs["images"].path.iterdir()) == ["street_a.jpg", "street_b.jpg"]
    for name, b in boxes.items():  # u2, v2 exclusive pixel indices: the pasted face's boxes shifted by 0.5
        got = np.array([[r["u1"] - 0.5, r["v1"] - 0.5, r["u2"] - 0.5, r["v2"] - 0.5] for r in rows if r["frame"] == name])
        assert len(got) and box_iou(got, b).max() >= 0.5
    assert set(rows[0]) >= {"frame", "u1", "v1", "u2", "v2", "score", "cls", "category", "class_id", "class_name"}


def test_detect_errors_are_one_line(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(StageError, match="no JPEG or PNG"):
        image_files(tmp_path / "empty")
    cv2.imwrite(str(tmp_path / "one.png"), np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(StageError, match="no image"):
        image_files(tmp_path, frames="two")
    out = subprocess.run([sys.executable, "-m", "flows.cli", "signs", "detect", str(tmp_path / "empty"), "--out",
                          str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode != 0 and out.stderr.strip().count("\n") == 0 and "no JPEG or PNG" in out.stderr


def test_stereo_flow_uses_the_chosen_detector(tiny_detector, tiny_verifier, tmp_path):
    from stages.signs import sign_detect
    from stages.synth.signs import SignSceneParams, stereo_calib
    from storage.kitti import write_calib
    from storage.stage import run_plain

    rng = np.random.default_rng(5)
    root = tmp_path / "stereo"
    for cam in ("image_2", "image_3"):
        (root / cam).mkdir(parents=True)
    img, boxes = _photo_with_signs(rng)
    cv2.imwrite(str(root / "image_2" / "000000.png"), img)
    cv2.imwrite(str(root / "image_3" / "000000.png"), img)
    (root / "calib").mkdir()
    write_calib(root / "calib" / "000000.txt", stereo_calib(SignSceneParams(width=200, height=120)))
    for detector, model, source in (("net", tiny_detector, "signnet"), ("verifier", tiny_verifier, "verifier")):
        res = run_plain(sign_detect.STAGE, sign_detect.SignDetectParams(detector=detector, net_min_score=0.2),
                        {"stereo": root, "model": model}, tmp_path / f"out_{detector}")
        rows = read_rows(res.outputs["detections"])
        assert res.metrics["source"] == source
        got = np.array([[r["u1"], r["v1"], r["u2"], r["v2"]] for r in rows]).reshape(-1, 4)
        assert len(got) and box_iou(got, boxes).max(0).min() >= 0.5
        assert {r["cls"] for r in rows} <= set(sign_net.SHAPES)
    with pytest.raises(StageError, match="go with detector=verifier or net"):  # detector=proposals' input
        run_plain(sign_detect.STAGE, sign_detect.SignDetectParams(detector="proposals"),
                  {"stereo": root, "model": tiny_detector}, tmp_path / "out2")


def test_one_default_detector_for_the_stereo_flow_and_plain_photos():
    """The stereo flow and `detect` share the default detector (proposals + SignVerifier, sign_verifier.pt);
    choosing another (-p sign_detect.detector=net or proposals) also makes its weights the default model."""
    from flows.signs import _detector
    from stages.signs import sign_detect

    assert sign_detect.SignDetectParams().detector == "verifier"
    assert pipelines.default_sources(pipelines.SIGNS)["detector_model"] == sign_detect.VERIFIER_WEIGHTS
    assert pipelines.default_sources(DETECT)["detector_model"] == sign_detect.VERIFIER_WEIGHTS
    assert sign_detect.Detector(sign_detect.VERIFIER_WEIGHTS).source == "verifier"
    assert sign_detect.load_classifier(sign_detect.CLASSIFIER_WEIGHTS) is not None
    assert sign_net.load(sign_detect.NET_WEIGHTS)[0] is not None
    assert [_detector(p) for p in (None, {}, {"sign_detect": {"detector": "net"}},
                                   {"sign_detect": sign_detect.SignDetectParams(detector="proposals")})] == [
        "verifier", "verifier", "net", "proposals"]
    with pytest.raises(StageError, match="detector must be one of"):
        sign_detect.STAGE.make_params({"detector": "cnn"})



def test_training_blur_keeps_a_crops_light_and_spreads_it_by_its_sigma():
    x = torch.zeros(3, 3, 32, 32)
    x[:, :, 16, 16] = 1.0
    y = sign_verifier.blur(x, torch.tensor([0.0, 0.6, 1.2]))
    assert torch.allclose(y[0], x[0], atol=1e-6)  # sigma 0: the crop as it was
    assert torch.allclose(y.sum((1, 2, 3)), x.sum((1, 2, 3)), atol=1e-4)
    assert 1.0 > y[1, 0, 16, 16] > y[2, 0, 16, 16] > 0.05


def _plates_in_and_out_of_cars(rng: np.random.Generator, h: int = 120, w: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """A photo with two identical blue-bordered white plates on the same background: one free (a sign), one
    inside a dark car body that begins more than half the plate's size away (a rear window, not a sign). What
    the verifier's own crop shows is the same for both; only farther around them do they differ. Returns the
    image and the sign's box."""
    img = _background(rng, h, w)
    left = rng.random() < 0.5
    boxes = []
    for free, x0 in ((True, 25 if left else 125), (False, 125 if left else 25)):
        pw, ph = int(rng.integers(14, 20)), int(rng.integers(10, 14))
        x, y = x0 + int(rng.integers(0, 25)), int(rng.integers(25, 45))
        if not free:  # the car body, with the background left as it was within 0.6 of the plate's size
            around = img.copy()
            cv2.rectangle(img, (x - pw, y - ph - 4), (x + 2 * pw, y + 2 * ph + 6), (40, 30, 150), -1)
            u1, v1, u2, v2 = x - int(0.6 * pw), y - int(0.6 * ph), x + pw + int(0.6 * pw), y + ph + int(0.6 * ph)
            img[v1:v2, u1:u2] = around[v1:v2, u1:u2]
        cv2.rectangle(img, (x, y), (x + pw - 1, y + ph - 1), (150, 60, 20), -1)
        cv2.rectangle(img, (x + 2, y + 2), (x + pw - 3, y + ph - 3), (245, 245, 245), -1)
        if free:
            boxes.append([x - 0.5, y - 0.5, x + pw - 0.5, y + ph - 0.5])
    return img, np.array(boxes, float)


def test_the_wide_crop_tells_a_plate_from_the_same_plate_in_a_car():
    """With `context` the verifier sees a second crop of what stands around a box (KITTI's direction plate
    and a car's rear window look alike in a 32 px crop of the box). Trained on photos where the same plate
    is a sign alone and background in a car, only the verifier with the wide crop learns which is which."""
    torch.set_num_threads(1)
    p = sign_verifier.VerifierParams()
    rect = sign_verifier.CLASSES.index("rectangle")

    def trained(context: float) -> sign_verifier.SignVerifier:
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        parts = []
        for _ in range(12):
            img, sign = _plates_in_and_out_of_cars(rng)
            parts.append(sign_verifier.image_samples(img, sign, np.array([rect]), np.array([-1]), rng, p, n_neg=60,
                                                     context=context))
        net = sign_verifier.SignVerifier(width=8, context=context)
        sign_verifier.fit(net, sign_verifier.Samples.cat(parts), epochs=8, batch=64, lr=1e-2, seed=0,
                          log=lambda *_: None)
        return net

    def ap(net) -> float:
        return _ap_on_drawn_photos(lambda img: sign_verifier.detect(net, img, sign_verifier.VerifierParams(min_score=0.05)),
                                   _plates_in_and_out_of_cars, n=8)

    wide, narrow = ap(trained(1.5)), ap(trained(0.0))
    assert wide >= 0.8 and wide >= narrow + 0.2, (wide, narrow)
