"""Screenshots of each job's recording as it opens (its default layout), for docs/figures/:
`recording_potholes.png` (a generated road through the potholes job), `recording_survey.png` (a rendered
drive through the survey job) and `recording_signs.png` (the real KITTI odometry stereo frames in the data
folder through the signs job; generated scenes where they are missing).

    python -m bench.figures [--jobs potholes,survey,signs] [--out docs/figures] [--work DIR] [--data DIR]

The jobs run into a store under --work (default /tmp/roadhealth-figures); a job whose recording is there
already is not run again (delete the folder to redraw from scratch). The viewer is rerun's native viewer,
headless, drawing with the machine's Vulkan adapter (without a GPU, Mesa's lavapipe: `apt-get install -y
mesa-vulkan-drivers`; bench/viewer.py), so no screen or browser is needed. A docs tool, not a test.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"
KITTI = "kitti_odom02_stereo"


def job_inputs(job: str, work: Path, data: Path) -> list[str]:
    """The job's `roadhealth` arguments (its input made first where it is generated)."""
    from flows.cli import main as cli

    if job == "potholes":
        road = work / "road"
        if not (road / "cloud.laz").exists():
            cli(["synth", "road", "--out", str(road), "--length", "30", "--points", "400000", "--seed", "0"])
        return ["potholes", str(road / "cloud.laz"), "--out", str(work / "potholes_out")]
    if job == "survey":
        drive = work / "drive"
        if not (drive / "drive.json").exists():
            cli(["synth", "drive", "--out", str(drive), "--duration-s", "8", "--seed", "0", "--no-mcap"])
        return ["survey", str(drive)]
    scenes = data / KITTI
    if not scenes.is_dir():
        scenes = work / "scenes"
        if not (scenes / "label_2").is_dir():
            cli(["signs", "synth", "--out", str(scenes), "--frames", "8", "--seed", "3"])
    return ["signs", str(scenes), "--out", str(work / "signs_out")]


def recording(job: str, work: Path, data: Path) -> Path:
    """The job's latest recording in the work store, running the job when there is none."""
    from flows.cli import main as cli

    store, survey = work / "store", f"fig-{job}"
    found = sorted((store / "recordings" / survey).glob("*.rrd"), key=lambda p: p.stat().st_size)
    if not found:
        args = job_inputs(job, work, data)
        if cli(["--store", str(store), *args, "--survey", survey]) != 0:
            raise SystemExit(f"the {job} job failed")
        found = sorted((store / "recordings" / survey).glob("*.rrd"), key=lambda p: p.stat().st_size)
    return found[-1]  # the run that computed (a cached rerun's recording holds only its log)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", default="potholes,survey,signs")
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--work", type=Path, default=Path("/tmp/roadhealth-figures"))
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--width", type=int, default=1600, help="width of the PNG written (the viewer draws 1920x1080)")
    args = ap.parse_args(argv)
    from PIL import Image

    from bench.viewer import NoViewer, open_and_settle, open_viewer, screenshot, view_reports

    args.work.mkdir(parents=True, exist_ok=True)
    for job in args.jobs.split(","):
        path = recording(job, args.work, args.data)
        try:
            with open_viewer() as viewer:  # a fresh viewer each: it keeps one layout per application
                timing = open_and_settle(viewer, [str(path)])
                png, reports = screenshot(viewer), view_reports(viewer)
        except NoViewer as e:
            print(f"skipped: {e}")
            return 0
        im = Image.open(io.BytesIO(png)).convert("RGB")
        im = im.resize((args.width, round(im.height * args.width / im.width)), Image.LANCZOS)
        out = args.out / f"recording_{job}.png"
        im.save(out, optimize=True)
        print(f"{out}: {path} drawn in full {timing['settled']:.1f} s after opening; view errors: {reports or 'none'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
