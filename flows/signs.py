"""`roadhealth signs`: traffic signs in 3D from KITTI-layout stereo (Study 2), and its generator and training.

    roadhealth signs DATA_DIR --out DIR [--store STORE] [--detections FILE] [--gt FILE] [--lidar]
                          [--poses FILE [--crs EPSG] [--route R --date D]]
    roadhealth signs compare SURVEY [--previous SURVEY] --store STORE   (repeat survey: kept, moved, missing, new)
    roadhealth signs detect IMAGES --out DIR [--store STORE] [--model FILE] [-p detect_images.KEY=VALUE]
    roadhealth signs synth --out DIR [--frames N] [--seed S] [--lidar] [--backgrounds KITTI_DIR]
    roadhealth signs train-rln --out DIR [--scenes N] [--frames N] [--epochs E]
    roadhealth signs train-detector --gtsdb DIR [--out FILE] [--negatives DIR]   (the default detector, SignVerifier)
    roadhealth signs train-detector --gtsdb DIR --kind net [--steps N]   (SignNet, detector=net)
    roadhealth signs train-detector [--out FILE] [--scenes N]      (detector=proposals' classifier)
    roadhealth signs train-depth --out FILE [--scenes N] [--epochs E]

stereo_depth -> sign_detect -> sign_mask -> sign_project -> rln -> sign_refine [-> sign_eval]
[-> sign_inventory], each a stage run through a Session (cached, recorded and indexed with --store; a
throwaway workspace without). With --poses, a store, --route and --date, a route's later survey is
compared with its previous sign survey as soon as its inventory is indexed (`signs compare` by hand).
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

from flows import pipelines
from flows.cli import param_option, requested_store, store_option
from flows.pipelines import DETECT, SIGN_COMPARE, SIGNS

STEP_COLOURS = {"gt": (255, 255, 255), "init": (255, 120, 0), "rln": (0, 220, 255), "refined": (0, 200, 0)}


def run_signs(session, data: Path, params: dict | None = None, until: str | None = None, **sources) -> dict:
    """The signs pipeline on one stereo folder (up to `until`); results by step name.

    `sources`: detections, gt, rln_model, depth_model, detector_model, poses (files; None: not given or the
    shipped default; detector_model's default follows sign_detect's `detector` param).
    """
    if sources.get("detector_model") is None:
        from stages.signs.sign_detect import WEIGHTS

        sources = {**sources, "detector_model": WEIGHTS[_detector(params)]}
    return pipelines.run(session, SIGNS, {"stereo": data, **sources}, params, steps=SIGNS.between(until=until))


def _detector(params: dict | None) -> str:
    """sign_detect's `detector` in a run's params (a params object or a dict of overrides)."""
    p = (params or {}).get("sign_detect")
    from stages.signs.sign_detect import SignDetectParams

    default = SignDetectParams.detector
    return getattr(p, "detector", None) or (p.get("detector", default) if isinstance(p, dict) else default)


def draw_boxes(ds, rows: list[dict], out_dir: Path) -> list[Path]:
    """Left images with each sign's reprojected box per step (and the truth when known)."""
    import cv2
    import numpy as np

    from stages.signs.sign_geometry import STEPS

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for frame in sorted({r["frame"] for r in rows}):
        img = ds.image(frame, 2)
        for r in (r for r in rows if r["frame"] == frame):
            boxes = [("gt", [r.get(f"gt_{k}") for k in ("u1", "v1", "u2", "v2")])]
            boxes += [(s, [r.get(f"{s}_{k}") for k in ("ru1", "rv1", "ru2", "rv2")]) for s in STEPS]
            for step, b in boxes:
                if None in b or any(np.isnan(b)):
                    continue
                cv2.rectangle(img, (int(round(b[0])), int(round(b[1]))), (int(round(b[2])), int(round(b[3]))),
                              STEP_COLOURS[step], 1)
            cv2.putText(img, f"{r['cls']} {r['z']:.1f}m", (int(r["u1"]), max(10, int(r["v1"]) - 3)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 255, 255), 1, cv2.LINE_AA)
        path = out_dir / f"{frame}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


def cmd_run(args) -> int:
    import torch

    from stages.signs import sign_eval
    from storage.kitti import KittiStereo
    from storage.runner import Session
    from storage.stage import StageError
    from storage.tables import read_rows

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    data = Path(args.data_dir)
    if not data.is_dir():
        raise StageError(f"{data}: no such folder")
    params = pipelines.parse_params(SIGNS, args.param)
    ds = KittiStereo.open(data)
    survey = args.survey or f"signs-{data.resolve().name}"
    sources = {"detections": args.detections, "gt": args.gt, "rln_model": args.rln, "depth_model": args.depth_model,
               "detector_model": args.detector, "poses": args.poses}
    if args.lidar:
        params.setdefault("sign_refine", {})["source"] = "lidar"
    if args.crs:
        params.setdefault("sign_inventory", {})["crs"] = args.crs
    meta = {"source_path": str(data), **({"route_id": args.route} if args.route else {}),
            **({"survey_date": args.date} if args.date else {})}
    store = requested_store(args)
    if args.frames:
        for step in ("stereo_depth", "sign_detect"):
            params.setdefault(step, {})["frames"] = args.frames
    with Session.open(store, survey_id=survey, flow="signs", survey_meta=meta,
                      args={"data": str(data), **{k: str(v) for k, v in sources.items()}, "lidar": args.lidar,
                            "param": args.param}) as session:
        results = run_signs(session, data, params, **sources)
        final = results["sign_eval" if "sign_eval" in results else "sign_refine"]
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(final.outputs["boxes"].path, args.out / "sign_boxes.parquet")
        if "sign_eval" in results:
            shutil.copyfile(final.outputs["eval"].path, args.out / "eval.parquet")
        if "sign_inventory" in results:
            for name, filename in (("signs", "signs.parquet"), ("views", "sign_views.parquet")):
                shutil.copyfile(results["sign_inventory"].outputs[name].path, args.out / filename)
        rows = read_rows(args.out / "sign_boxes.parquet")
        images = draw_boxes(ds, rows, args.out / "images")
        summary = session.summary()
        warnings = [(r.stage, w) for r in session.results for w in r.warnings]
    print(summary)
    for stage, w in warnings:
        print(f"warning ({stage}): {w}")
    print(f"{len(rows)} sign box(es) in {len({r['frame'] for r in rows})} frame(s); {len(images)} image(s) in "
          f"{args.out / 'images'}; {time.perf_counter() - t0:.1f} s")
    if "sign_eval" in results:
        print(sign_eval.format_summary(read_rows(args.out / "eval.parquet")))
    if "sign_inventory" in results:
        signs = read_rows(args.out / "signs.parquet")
        print(f"inventory: {len(signs)} physical sign(s), {sum(s['n_views'] >= 3 for s in signs)} seen in >= 3 frames: "
              f"{args.out / 'signs.parquet'} (views behind each: {args.out / 'sign_views.parquet'})")
        if store is not None and args.route and args.date:
            from storage.store import Store

            st = Store(store)
            if st.catalog.previous_sign_survey(survey):
                print_changes(compare_signs(st, survey))
    return 0


def signs_artifact(store, survey_id: str):
    """The survey's latest sign inventory: the one the catalog's `signs` rows were indexed from."""
    from storage.runner import Artifact
    from storage.stage import StageError

    row = store.catalog.latest_signs_artifact(survey_id)
    if row is None:
        raise StageError(f"survey {survey_id!r} has no sign inventory in {store.root}; run `roadhealth signs "
                         f"DATA_DIR --poses FILE --store ...` first")
    return Artifact(row["artifact_id"], store.resolve(row["path"]), "signs", "signs")


def compare_signs(store, current: str, previous: str | None = None, params: dict | None = None) -> dict:
    """Match `current`'s signs against `previous` (default: the route's previous sign survey) and record the
    tracks and changes in the catalog (`sign_tracks`, `sign_history`)."""
    from storage.runner import Session
    from storage.stage import StageError
    from storage.tables import read_rows

    previous = previous or store.catalog.previous_sign_survey(current)
    if previous is None:
        raise StageError(f"survey {current!r} has no earlier sign survey of its route to compare with")
    inputs = {"previous": signs_artifact(store, previous), "current": signs_artifact(store, current)}
    with Session.open(store, survey_id=current, flow="sign_compare", args={"previous": previous}) as session:
        result = pipelines.run(session, SIGN_COMPARE, inputs, params)["sign_match"]
    matches = read_rows(result.outputs["matches"].path)
    tracks = store.catalog.record_sign_tracks(previous, current, result.run_id, matches)
    return {"previous": previous, "current": current, "result": result, "matches": matches, "tracks": tracks}


def print_changes(out: dict) -> None:
    m = out["result"].metrics
    print(f"signs of {out['current']} vs {out['previous']}: " + ", ".join(
        f"{m[f'n_{s}']} {s}" for s in ("kept", "moved", "missing", "new")))
    for r in out["matches"]:
        if r["status"] != "kept":
            dist = f" by {r['distance_m']:.2f} m (threshold {r['moved_threshold_m']:.2f} m)" if r["distance_m"] else ""
            print(f"  {r['status']:7s} {r['cls']:9s} {r['sign_id'] or r['previous_sign_id']} at "
                  f"({r['x']:.1f}, {r['y']:.1f}, {r['z']:.1f}){dist}")


def cmd_compare(args) -> int:
    from storage.store import Store

    params = pipelines.parse_params(SIGN_COMPARE, args.param)
    print_changes(compare_signs(Store(args.store), args.survey, args.previous, params))
    print(f"\nquery it:  roadhealth --store {args.store} sql \"SELECT * FROM sign_history WHERE survey_id="
          f"'{args.survey}'\"")
    return 0


def cmd_detect(args) -> int:
    import torch

    from storage.runner import Session
    from storage.stage import StageError
    from storage.tables import read_rows

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    if not args.images.exists():
        raise StageError(f"{args.images}: no such file or folder")
    params = pipelines.parse_params(DETECT, args.param)
    survey = args.survey or f"detect-{args.images.resolve().name}"
    with Session.open(requested_store(args), survey_id=survey, flow="detect",
                      survey_meta={"source_path": str(args.images)},
                      args={"images": str(args.images), "model": str(args.model), "param": args.param}) as session:
        results = pipelines.run(session, DETECT, {"images": args.images, "detector_model": args.model}, params)
        res = results["detect_images"]
        args.out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(res.outputs["detections"].path, args.out / "detections.parquet")
        images = args.out / "images"
        shutil.rmtree(images, ignore_errors=True)
        shutil.copytree(res.outputs["images"].path, images)
        summary = session.summary()
    rows = read_rows(args.out / "detections.parquet")
    print(summary)
    n_images = res.metrics.get("n_images", "?")
    print(f"{len(rows)} sign(s) in {n_images} image(s): {args.out / 'detections.parquet'}, annotated images in "
          f"{images}; {time.perf_counter() - t0:.1f} s")
    return 0


def generate(out: Path, n_sets: int, frames: int, seed: int, backgrounds: str = "", lidar: bool = False,
             supersample: int = 1, signs_per_frame: int = 3, inverted_faces: float = 0.0,
             sign_supersample: int = 0) -> list[Path]:
    """`n_sets` scene folders under out (seeds seed, seed+1, ...)."""
    from stages.synth.signs import SignSceneParams, make_sign_scenes

    dirs = []
    for k in range(n_sets):
        d = out / f"scenes_{seed + k:04d}"
        make_sign_scenes(SignSceneParams(n_frames=frames, seed=seed + k, backgrounds=backgrounds, lidar=lidar,
                                         supersample=supersample, sign_supersample=sign_supersample,
                                         signs_per_frame=signs_per_frame,
                                         inverted_faces=inverted_faces), d)
        dirs.append(d)
    return dirs


def rln_matched(session, data: Path, detections: Path | None = None) -> tuple:
    """The pipeline's initial boxes of one scene folder matched to the truth: rows, their 2D truth (n, 4)
    and the depth artifact."""
    import numpy as np

    from stages.signs import sign_eval
    from storage.tables import read_rows

    results = run_signs(session, data, until="sign_project", detections=detections)
    rows = read_rows(results["sign_project"].outputs["boxes"].path)
    truth = sign_eval.read_truth(data / "signs_truth.parquet")
    pairs = sign_eval.match(rows, truth, 0.3)
    gt = np.array([[truth[j][k] for k in ("u1", "v1", "u2", "v2")] for _, j in pairs], np.float64).reshape(-1, 4)
    return [rows[i] for i, _ in pairs], gt, results["stereo_depth"].outputs["depth"].path


def rln_samples(session, data: Path, detections: Path | None = None, copies: int = 0, seed: int = 0,
                crop: int | None = None, mirror: bool = False) -> tuple:
    """Training tensors of one scene folder: the pipeline's initial boxes matched to the truth, plus
    `copies` perturbed variants of each (augmentation); with `mirror`, all of them also in the
    horizontally flipped images (the signs' appearance seen twice as often)."""
    import numpy as np
    import torch

    from stages.signs import rln
    from stages.signs.sign_geometry import boxes_of
    from storage.kitti import KittiStereo

    crop = crop or rln.CROP
    rows, gt, depth = rln_matched(session, data, detections)
    boxes = rln.perturb(boxes_of(rows, "init_"), np.random.default_rng(seed), copies)
    ds = KittiStereo.open(data)
    reps = copies + 1
    parts = [(*rln.build_inputs(ds, depth, rows * reps, boxes, crop), torch.from_numpy(np.tile(gt, (reps, 1))))]
    if mirror:
        width = ds.image(rows[0]["frame"], 2).shape[1] if rows else 0
        flipped = rln.mirror_edges(gt, width)
        parts.append((*rln.build_inputs(ds, depth, rows * reps, rln.mirror_boxes(boxes), crop, mirror=True),
                      torch.from_numpy(np.tile(flipped, (reps, 1)))))
    return tuple(torch.cat(t) for t in zip(*parts))


def cmd_train_rln(args) -> int:
    import torch

    from stages.signs import rln
    from storage.runner import Session

    torch.set_num_threads(1)  # tiny nets: one thread is faster than two on a shared CPU
    t0 = time.perf_counter()
    test_groups = 1
    work = Path(tempfile.mkdtemp(prefix="rln-scenes-"))
    try:
        dirs = [Path(d) for d in args.data] if args.data else generate(
            work, args.scenes, args.frames, args.seed, args.backgrounds, signs_per_frame=args.signs_per_frame,
            supersample=args.supersample, sign_supersample=args.sign_supersample)
        with Session.open(requested_store(args), survey_id=args.survey, flow="signs-train-rln",
                          args={"scenes": args.scenes, "frames": args.frames, "seed": args.seed, "epochs": args.epochs,
                                "supersample": args.supersample, "sign_supersample": args.sign_supersample,
                                "augment": args.augment, "mirror": args.mirror, "passes": args.passes,
                                "crop": args.crop, "flip": args.flip, "width": args.width}) as session:
            detections = [Path(d) / "label_2" if args.gt_boxes else None for d in dirs]
            samples = [rln_samples(session, d, det, copies=0 if k < test_groups else args.augment, seed=args.seed + k,
                                   crop=args.crop, mirror=args.mirror and k >= test_groups)
                       for k, (d, det) in enumerate(zip(dirs, detections))]
            t_data = time.perf_counter() - t0
            torch.save(samples, work / "samples.pt")
            res = session.run(rln.TRAIN_STAGE, rln.RlnTrainParams(epochs=args.epochs, seed=args.seed,
                                                                  test_groups=test_groups, passes=args.passes,
                                                                  flip=args.flip, width=args.width),
                              {"samples": work / "samples.pt"})
            figures = dict(res.metrics)
            figures.update(split_test_passes(session, res.outputs["model"].path, dirs[:test_groups],
                                             detections[:test_groups]))
            figures["command"] = " ".join(["roadhealth", "signs", "train-rln", *args.argv[args.argv.index("train-rln") + 1:]])
            figures["wall_seconds"] = time.perf_counter() - t0
            args.out.mkdir(parents=True, exist_ok=True)
            for art in res.outputs.values():
                shutil.copyfile(art.path, args.out / art.path.name)
            ckpt = torch.load(args.out / "rln.pt", map_location="cpu", weights_only=True)
            torch.save({**ckpt, "figures": figures}, args.out / "rln.pt")  # how to make it again, and how good
            (args.out / "rln_metrics.json").write_text(json.dumps(figures, indent=2))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(f"RLN trained on {figures['n_train']} samples (signs and perturbed copies), tested on {figures['n_test']} "
          f"signs from unseen scenes "
          f"({figures['device']}, data {t_data:.0f} s, training {figures['train_seconds']:.0f} s)")
    for name in ("train", "test"):
        if f"{name}_reproj_error_init_pct" in figures:
            print(f"{name:>6}: reprojection error {figures[f'{name}_reproj_error_init_pct']:.2f}% -> "
                  f"{figures[f'{name}_reproj_error_rln_pct']:.2f}% after one RLN pass")
    if "test_reproj_error_rln_passes_pct" in figures:
        print(f"  test: {figures['test_reproj_error_rln_passes_pct']:.2f}% after {args.passes} passes (re-cropped)")
    print(f"wrote {args.out / 'rln.pt'}, {args.out / 'loss_curve.png'}, {args.out / 'rln_metrics.json'}"
          + (f" (run {res.run_id} in the store)" if res.run_id else ""))
    return 0


def split_test_passes(session, model_path: Path, dirs: list[Path], detections: list) -> dict:
    """The split test's reprojection error after all of the checkpoint's passes, each re-cropping its
    scene's images around the previous pass's boxes (the training figures see one pass only)."""
    import numpy as np

    from stages.signs import rln, sign_eval
    from stages.signs.sign_geometry import boxes_of, reproject_box
    from storage.kitti import KittiStereo

    net = rln.load_rln(model_path)
    errors = []
    for d, det in zip(dirs, detections):
        rows, gt, depth = rln_matched(session, d, det)
        if rows:
            ds = KittiStereo.open(d)
            boxes = rln.refine_boxes(net, ds, depth, rows, boxes_of(rows, "init_"))
            errors.append(sign_eval.reprojection_error(
                np.array([reproject_box(ds.calib(r["frame"]).P2, b) for r, b in zip(rows, boxes)]), gt))
    return {"test_reproj_error_rln_passes_pct": float(np.concatenate(errors).mean()), "passes": net.passes,
            "flip": net.flip} if errors else {}


def cmd_train_detector(args) -> int:
    """Without --gtsdb: detector=proposals' classifier on generated scenes; with it, the default detector
    (SignVerifier: GTSDB photos, generated scenes, sign-free photos) or, with --kind net, SignNet."""
    import torch

    from stages.signs import sign_detect, sign_net, sign_verifier
    from storage.stage import StageError

    torch.set_num_threads(1)  # tiny nets: one thread is faster than two on a shared CPU
    negatives = [p for n in args.negatives for p in (sorted(Path(n).glob("*.png")) + sorted(Path(n).glob("*.jpg"))
                                                      if Path(n).is_dir() else [Path(n)])]
    if args.gtsdb is None:
        out = args.out or sign_detect.CLASSIFIER_WEIGHTS
        seed = 500 if args.seed is None else args.seed
        with tempfile.TemporaryDirectory(prefix="det-scenes-") as work:
            dirs = generate(Path(work), args.scenes, args.frames, seed, args.backgrounds,
                            inverted_faces=args.inverted_faces)
            figures = sign_detect.train_detector(dirs, out, epochs=args.epochs or 12, seed=seed, negatives=negatives)
        print(f"detector classifier: {figures['n_samples']} crops ({figures['n_negatives']} from sign-free photos), "
              f"held-out accuracy {figures['test_accuracy']:.3f}; "
              f"wrote {figures['weights']} ({figures['bytes']} bytes)")
        return 0
    command = " ".join(["roadhealth", "signs", "train-detector", *args.argv[args.argv.index("train-detector") + 1:]])
    if not (args.gtsdb / "gt.txt").is_file():
        raise StageError(f"{args.gtsdb}: no gt.txt (a GTSDB folder: gt.txt and images/*.jpg)")
    if args.proposer is not None and not args.proposer.is_file():
        raise StageError(f"{args.proposer}: no such proposer weights (SignNet's, e.g. stages/signs/weights/sign_net.pt)")
    if args.unlabelled_signs is not None and not args.unlabelled_signs.is_file():
        raise StageError(f"{args.unlabelled_signs}: no such labels file (image,u1,v1,u2,v2,shape)")
    if args.kind == "verifier":
        torch.set_num_threads(2)
        out = args.out or sign_detect.VERIFIER_WEIGHTS
        with tempfile.TemporaryDirectory(prefix="det-scenes-") as work:
            dirs = generate(Path(work), args.scenes, args.frames, 500, args.backgrounds,
                            inverted_faces=args.inverted_faces)
            fig = sign_verifier.train_and_report(args.gtsdb, out, dirs, negatives, epochs=args.epochs or 20,
                                                 seed=0 if args.seed is None else args.seed, n_val=args.val,
                                                 proposer_path=args.proposer, info_plates=args.info_plates,
                                                 unlabelled=args.unlabelled_signs, blur_p=args.blur_share, width=args.width,
                                                 context=args.context,
                                                 command=command)
        print(f"sign detector (proposals + SignVerifier): {fig['n_train_images']} GTSDB photos, {fig['n_crops']} crops, "
              f"{fig['epochs']} epochs in {fig['train_seconds']:.0f} s ({fig['train_cpu_seconds']:.0f} CPU s, "
              f"{fig['threads']} threads, {fig['device']}); validation split ({fig['n_val_images']} photos, "
              f"{fig['val_boxes']} signs): AP@0.5 {fig['val_ap50']:.3f}, max recall {fig['val_max_recall']:.3f}; "
              f"{1 / fig['val_seconds_per_image']:.1f} images/s at 1360x800")
        print(f"wrote {fig['weights']} ({fig['bytes']} bytes), {fig['loss_png']}, {fig['pr_png']}, "
              f"{sign_net.metrics_json(fig['weights'])}")
        return 0
    if not (args.gtsdb / "gt.txt").is_file():
        raise StageError(f"{args.gtsdb}: no gt.txt (a GTSDB folder: gt.txt and images/*.jpg)")
    out = args.out or sign_detect.NET_WEIGHTS
    command = " ".join(["roadhealth", "signs", "train-detector", *args.argv[args.argv.index("train-detector") + 1:]])
    fig = sign_net.train_and_report(args.gtsdb, out, steps=args.steps, batch=args.batch,
                                    seed=0 if args.seed is None else args.seed, n_val=args.val, width=args.width,
                                    crop=args.crop, command=command, lr=args.lr, init=args.init,
                                    unlabelled=args.unlabelled_signs)
    print(f"sign detector: {fig['n_train_images']} GTSDB photos, {args.steps} steps of {args.batch} crops in "
          f"{fig['train_seconds']:.0f} s ({fig['device']}); validation split ({fig['n_val_images']} photos, "
          f"{fig['val_boxes']} signs): AP@0.5 {fig['val_ap50']:.3f}, at score {fig['min_score']:.2f} precision "
          f"{fig['val_precision_at_min_score']:.3f} recall {fig['val_recall_at_min_score']:.3f}; "
          f"{1 / fig['val_seconds_per_image']:.1f} images/s at 1360x800")
    print(f"wrote {fig['weights']} ({fig['bytes']} bytes), {fig['loss_png']}, {fig['pr_png']}, "
          f"{sign_net.metrics_json(fig['weights'])}")
    return 0


def cmd_train_depth(args) -> int:
    import torch

    from stages.signs.depth_net import train_depth_net

    torch.set_num_threads(1)  # tiny nets: one thread is faster than two on a shared CPU
    with tempfile.TemporaryDirectory(prefix="depth-scenes-") as work:
        dirs = generate(Path(work), args.scenes, args.frames, args.seed)
        figures = train_depth_net(dirs, args.out, epochs=args.epochs, seed=args.seed)
    print(f"depth net: {figures['n_frames']} frames, {figures['epochs']} epochs in {figures['seconds']:.0f} s, "
          f"smooth-L1 {figures['loss_first']:.3f} -> {figures['loss_last']:.3f}; wrote {args.out}")
    return 0


def cmd_synth(args) -> int:
    from stages.synth.signs import SignSceneParams, make_sign_scenes

    t0 = time.perf_counter()
    params = SignSceneParams(n_frames=args.frames, seed=args.seed, lidar=args.lidar, backgrounds=args.backgrounds,
                             width=args.width, height=args.height, fx=721.5377 * args.width / 1242,
                             supersample=args.supersample)
    truth = make_sign_scenes(params, args.out)
    print(f"wrote {args.frames} stereo frame(s) with {len(truth)} sign(s) to {args.out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0


def register(subparsers) -> None:
    top = subparsers.add_parser("signs", help="traffic signs in 3D from KITTI-layout stereo; also synth, train-rln, "
                                              "train-detector, train-depth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = top.add_subparsers(dest="signs_command", metavar="SUBCOMMAND", required=True)
    run = sub.add_parser("run", help="the signs pipeline on a stereo folder (the default: `roadhealth signs DATA_DIR`)",
                         description=__doc__, epilog=pipelines.params_pointer(SIGNS),
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("data_dir", type=Path, help="KITTI-layout folder: image_2/, image_3/, calib/ or calib.txt")
    run.add_argument("--out", type=Path, required=True, help="folder for sign_boxes.parquet, eval.parquet, images/")
    run.add_argument("--detections", type=Path, default=None,
                     help="external detections: CSV/Parquet frame,u1,v1,u2,v2,cls,score or a label_2 folder")
    run.add_argument("--gt", type=Path, default=None, help="ground truth (same formats, or signs_truth.parquet)")
    run.add_argument("--lidar", action="store_true", help="refine on velodyne/ points instead of stereo")
    run.add_argument("--poses", type=Path, default=None,
                     help="KITTI poses file (camera-to-world, one line a frame): fuse the boxes into a sign inventory")
    run.add_argument("--crs", default="", help="the poses' world frame is this projected CRS (x east, y north, z up; "
                                               "e.g. EPSG:32632): signs get lat/lon; = -p sign_inventory.crs=...")
    run.add_argument("--route", default=None, help="route id: a later survey of the route is compared with its "
                                                   "previous sign survey (with --store, --poses and --date)")
    run.add_argument("--date", default=None, help="survey date (YYYY-MM-DD)")
    run.add_argument("--rln", type=Path, default=None, help="RLN checkpoint (default: the shipped weights)")
    run.add_argument("--detector", type=Path, default=None,
                     help="sign detector checkpoint for sign_detect's detector (default verifier: SignVerifier "
                          "weights; -p sign_detect.detector=net: SignNet's; =proposals: SignClassifier's; any: a "
                          "TorchScript detector); default: the chosen detector's shipped weights")
    run.add_argument("--depth-model", type=Path, default=None,
                     help="learned depth net checkpoint (from train-depth) instead of SGBM")
    run.add_argument("--frames", default="", help="comma-separated frame names (default: all)")
    run.add_argument("--survey", default=None, help="survey id (default: signs-<folder name>)")
    param_option(run, "E.g. -p sign_mask.grabcut_iters=5 -p stereo_depth.num_disparities=192.")
    store_option(run)
    run.set_defaults(func=cmd_run)

    cmp = sub.add_parser("compare", help="match a survey's signs to the previous sign survey of its route",
                         description="kept, moved, missing and new signs of a repeat survey (catalog: sign_tracks, "
                                     "sign_history)", epilog=pipelines.params_pointer(SIGN_COMPARE),
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    cmp.add_argument("survey", help="the current survey id")
    cmp.add_argument("--previous", default=None, help="survey to compare with (default: the route's previous one)")
    param_option(cmp, "E.g. -p sign_match.moved_min_m=0.5.")
    store_option(cmp)
    cmp.set_defaults(func=cmd_compare)

    det = sub.add_parser("detect", help="traffic signs on a folder of photos (JPEG/PNG, no calibration)",
                         description="traffic signs on a folder of photos: DIR/detections.parquet (frame = file stem, "
                                     "u1 v1 u2 v2 in pixels with u2, v2 exclusive, score, cls = shape, category, "
                                     "class_id, class_name) and DIR/images/ (annotated)",
                         epilog=pipelines.params_pointer(DETECT), formatter_class=argparse.RawDescriptionHelpFormatter)
    det.add_argument("images", type=Path, help="folder of JPEG/PNG images (or one image)")
    det.add_argument("--out", type=Path, required=True, help="folder for detections.parquet and images/")
    det.add_argument("--model", type=Path, default=None,
                     help="SignVerifier or SignNet weights, or a TorchScript detector (default: the stereo flow's "
                          "default detector, stages/signs/weights/sign_verifier.pt)")
    det.add_argument("--survey", default=None, help="survey id (default: detect-<folder name>)")
    param_option(det, "E.g. -p detect_images.min_score=0.5 -p detect_images.max_height=600.")
    store_option(det)
    det.set_defaults(func=cmd_detect)

    synth = sub.add_parser("synth", help="generate stereo sign scenes with exact truth", description="generate stereo sign scenes")
    synth.add_argument("--out", type=Path, required=True)
    synth.add_argument("--frames", type=int, default=10)
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--width", type=int, default=1242)
    synth.add_argument("--height", type=int, default=375)
    synth.add_argument("--supersample", type=int, default=2)
    synth.add_argument("--lidar", action="store_true", help="also write LiDAR-like velodyne/ scans")
    synth.add_argument("--backgrounds", default="", help="KITTI stereo folder whose frames serve as backgrounds")
    synth.set_defaults(func=cmd_synth)

    train = sub.add_parser("train-rln", help="train the Reprojection Loss Network", description="train the RLN")
    train.add_argument("--out", type=Path, required=True, help="folder for rln.pt, loss_curve.png, rln_metrics.json")
    train.add_argument("--data", nargs="*", default=None, help="scene folders with signs_truth.parquet "
                                                               "(default: generate --scenes folders)")
    train.add_argument("--scenes", type=int, default=12, help="generated scene folders; the first is the test split")
    train.add_argument("--frames", type=int, default=8, help="frames per generated folder")
    train.add_argument("--signs-per-frame", type=int, default=5)
    train.add_argument("--epochs", type=int, default=50)
    train.add_argument("--augment", type=int, default=6, help="perturbed copies of each training box")
    train.add_argument("--mirror", action=argparse.BooleanOptionalAction, default=True,
                       help="also train on the horizontally flipped images (exact mirrored geometry)")
    train.add_argument("--passes", type=int, default=1, help="refinement passes at inference")
    train.add_argument("--crop", type=int, default=None, help="crop side in pixels (even; default the net's)")
    train.add_argument("--width", type=int, default=16, help="channels of the net's first layer")
    train.add_argument("--flip", action=argparse.BooleanOptionalAction, default=True,
                       help="at inference, average the edges found in the image and in its mirror image")
    train.add_argument("--supersample", type=int, default=1,
                       help="generator anti-aliasing (rays per pixel side) of the whole image")
    train.add_argument("--sign-supersample", type=int, default=4,
                       help="rays per pixel side around each sign (the benchmark renders whole images at 4: the "
                            "crops the net sees are the same pixels, at a fraction of the cost)")
    train.add_argument("--seed", type=int, default=100)
    train.add_argument("--backgrounds", default="", help="KITTI stereo folder as real backgrounds")
    train.add_argument("--gt-boxes", action="store_true", help="train on truth boxes instead of the built-in detector")
    train.add_argument("--survey", default="signs-rln-training", help="survey id for the store")
    store_option(train)
    train.set_defaults(func=cmd_train_rln)

    det = sub.add_parser("train-detector", help="train a sign detector: with --gtsdb the default one (SignVerifier) "
                                                "or SignNet, without it detector=proposals' classifier",
                         description="with --gtsdb DIR: the default detector (colour proposals + SignVerifier, for the "
                                     "stereo flow and `signs detect`) on GTSDB photos, generated scenes and sign-free "
                                     "photos (--negatives), or with --kind net SignNet (detector=net) from scratch on "
                                     "GTSDB; without --gtsdb: detector=proposals' classifier on generated scenes; seeded")
    det.add_argument("--out", type=Path, default=None,
                     help="weights file to write (default: the shipped weights, stages/signs/weights/sign_verifier.pt, "
                          "sign_net.pt with --kind net, sign_detector.pt without --gtsdb; with --gtsdb their metrics json "
                          "and loss and PR curves beside them)")
    det.add_argument("--seed", type=int, default=None, help="default 500 (generated scenes) or 0 (--gtsdb)")
    det.add_argument("--scenes", type=int, default=6, help="generated scene folders (seeds 500+)")
    det.add_argument("--frames", type=int, default=8)
    det.add_argument("--epochs", type=int, default=None, help="default 20 (SignVerifier) or 12 (classifier)")
    det.add_argument("--backgrounds", default="")
    det.add_argument("--negatives", nargs="*", default=[], metavar="IMAGE_OR_DIR",
                     help="real photos without any traffic sign (PNG files or folders): their proposals are background")
    det.add_argument("--inverted-faces", type=float, default=0.0,
                     help="fraction of generated signs drawn as white plates with a coloured border")
    net = det.add_argument_group("real photos (with --gtsdb)")
    net.add_argument("--gtsdb", type=Path, default=None,
                     help="GTSDB folder (gt.txt and images/*.jpg, e.g. ../shared/data/gtsdb_train)")
    net.add_argument("--kind", choices=("verifier", "net"), default="verifier",
                     help="verifier: colour proposals + SignVerifier (the default detector); net: SignNet")
    net.add_argument("--proposer", type=Path, default=None, metavar="SIGNNET_PT",
                     help="SignNet weights (trained on the same split, e.g. stages/signs/weights/sign_net.pt) whose "
                          "boxes join the colour proposals, in training and after; they go into the verifier's file")
    net.add_argument("--info-plates", type=int, default=0, metavar="N",
                     help="drawn information plates (direction, street-name, blue and yellow plates, which GTSDB "
                          "never labels) pasted into a copy of each training photo as rectangle signs (default 0)")
    net.add_argument("--unlabelled-signs", type=Path, default=None, metavar="CSV",
                     help="our labels of the real signs GTSDB leaves unlabelled (image,u1,v1,u2,v2,shape; shape "
                          "'unsure' for can't-tell), e.g. bench/labels/gtsdb_unlabelled_signs.csv: signs in "
                          "training, ignored in validation")
    net.add_argument("--blur-share", type=float, default=0.0, metavar="P",
                     help="share of the verifier's training crops blurred by up to 1.2 px (cameras blurrier than "
                          "GTSDB's; default 0)")
    net.add_argument("--context", type=float, default=0.0, metavar="PAD",
                     help="the verifier also sees a wide crop with this fraction of the box on each side (its "
                          "pole, what stands behind and around it; e.g. 1.5; default 0: the box's crop only)")
    net.add_argument("--steps", type=int, default=2000, help="SignNet's training batches")
    net.add_argument("--batch", type=int, default=16)
    net.add_argument("--crop", type=int, default=160, help="training crop side (px of the half-size photo)")
    net.add_argument("--width", type=int, default=16, help="channels of the net's (SignNet's or the verifier's) first stage")
    net.add_argument("--val", type=int, default=120, help="photos held out as the validation split")
    net.add_argument("--lr", type=float, default=3e-3, help="peak learning rate (one-cycle schedule)")
    net.add_argument("--init", type=Path, default=None,
                     help="continue from these SignNet weights (same seed and --val: the same validation split)")
    det.set_defaults(func=cmd_train_detector)
    depth = sub.add_parser("train-depth", help="train the learned stereo depth net",
                           description="train the learned stereo depth net (stereo_depth checkpoint=...)")
    depth.add_argument("--out", type=Path, required=True, help="checkpoint file to write")
    depth.add_argument("--scenes", type=int, default=3)
    depth.add_argument("--frames", type=int, default=8)
    depth.add_argument("--epochs", type=int, default=10)
    depth.add_argument("--seed", type=int, default=700)
    depth.set_defaults(func=cmd_train_depth)
