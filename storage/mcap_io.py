"""MCAP drives: foxglove CompressedImage (JPEG) frames and LocationFix GNSS, written and read back.

A drive recorded by a vehicle logger is usually one MCAP file; the survey flow reads frames and
fixes from it with the same code that the synthetic generator uses to write one.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_TOPIC = "/camera/image/compressed"
GNSS_TOPIC = "/gnss/fix"


class McapError(ValueError):
    """An MCAP file that cannot be read as a drive; the message is one line for the user."""


@dataclass(frozen=True)
class GnssFix:
    t_s: float
    lat: float
    lon: float
    alt: float


def _stamp(t_s: float):
    from google.protobuf.timestamp_pb2 import Timestamp

    ts = Timestamp()
    ts.FromNanoseconds(int(round(t_s * 1e9)))
    return ts


def write_drive_mcap(path: str | os.PathLike, frames: Iterable[tuple[float, bytes]], fixes: Iterable[GnssFix],
                     t0_ns: int = 0, image_topic: str = IMAGE_TOPIC, gnss_topic: str = GNSS_TOPIC) -> Path:
    """Write (time, JPEG bytes) frames and GNSS fixes as foxglove messages; times are seconds from t0_ns."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from mcap_protobuf.writer import Writer

    from storage.atomic import atomic_path

    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        writer = Writer(f)
        events = [(t, 0, data) for t, data in frames] + [(fix.t_s, 1, fix) for fix in fixes]
        for t_s, kind, payload in sorted(events, key=lambda e: (e[0], e[1])):
            ns = t0_ns + int(round(t_s * 1e9))
            if kind == 0:
                msg = CompressedImage(timestamp=_stamp(ns / 1e9), frame_id="camera", data=payload, format="jpeg")
                writer.write_message(image_topic, msg, log_time=ns, publish_time=ns)
            else:
                msg = LocationFix(timestamp=_stamp(ns / 1e9), frame_id="gnss", latitude=payload.lat,
                                  longitude=payload.lon, altitude=payload.alt)
                writer.write_message(gnss_topic, msg, log_time=ns, publish_time=ns)
        writer.finish()
    return path


def _messages(path: Path, topics: list[str] | None) -> Iterator[tuple[str, int, object]]:
    """(topic, log time ns, decoded protobuf) in log-time order."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            for _, channel, message, proto in reader.iter_decoded_messages(topics, log_time_order=True):
                yield channel.topic, message.log_time, proto
    except Exception as exc:  # mcap raises its own and struct/EOF errors for damaged files
        raise McapError(f"{path}: not a readable MCAP drive ({type(exc).__name__}: {exc})") from None


def mcap_topics(path: str | os.PathLike) -> dict[str, str]:
    """Topic -> schema name, from the summary (fails with one line on a damaged file)."""
    from mcap.reader import make_reader

    path = Path(path)
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception as exc:
        raise McapError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
    if summary is None:
        raise McapError(f"{path}: MCAP file has no summary (truncated?)")
    return {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}


def _pick_topic(topics: dict[str, str], schema: str, preferred: str | None) -> str | None:
    if preferred and preferred in topics:
        return preferred
    found = sorted(t for t, s in topics.items() if s == schema)
    return found[0] if found else None


def read_mcap_images(path: str | os.PathLike, topic: str | None = None) -> Iterator[tuple[float, bytes]]:
    """Yield (seconds since the first message, compressed image bytes) from a CompressedImage topic."""
    path = Path(path)
    topics = mcap_topics(path)
    topic = _pick_topic(topics, "foxglove.CompressedImage", topic)
    if topic is None:
        raise McapError(f"{path}: no foxglove.CompressedImage topic (have {', '.join(sorted(topics)) or 'none'})")
    t0 = None
    for _, log_ns, msg in _messages(path, [topic]):
        t = msg.timestamp.ToNanoseconds() / 1e9 or log_ns / 1e9
        t0 = t if t0 is None else t0
        yield t - t0, bytes(msg.data)


def read_mcap_gnss(path: str | os.PathLike, topic: str | None = None) -> list[GnssFix]:
    """All LocationFix messages, times relative to the first image (or first fix without images)."""
    path = Path(path)
    topics = mcap_topics(path)
    gnss_topic = _pick_topic(topics, "foxglove.LocationFix", topic)
    if gnss_topic is None:
        return []
    image_topic = _pick_topic(topics, "foxglove.CompressedImage", None)
    t_image0 = None
    raw = []
    for topic, _, msg in _messages(path, [gnss_topic] + ([image_topic] if image_topic else [])):
        t = msg.timestamp.ToNanoseconds() / 1e9
        if topic == gnss_topic:
            raw.append((t, msg.latitude, msg.longitude, msg.altitude))
        elif t_image0 is None:
            t_image0 = t
    t0 = t_image0 if t_image0 is not None else (raw[0][0] if raw else 0.0)
    fixes = [GnssFix(t - t0, lat, lon, alt) for t, lat, lon, alt in raw]
    return fixes


def gnss_to_local(lat: np.ndarray, lon: np.ndarray, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    """East/north metres from an origin (equirectangular: exact enough over a survey drive)."""
    r = 6378137.0
    east = np.radians(np.asarray(lon) - lon0) * r * np.cos(np.radians(lat0))
    north = np.radians(np.asarray(lat) - lat0) * r
    return east, north


def local_to_gnss(east: np.ndarray, north: np.ndarray, lat0: float, lon0: float) -> tuple[np.ndarray, np.ndarray]:
    r = 6378137.0
    lat = lat0 + np.degrees(np.asarray(north) / r)
    lon = lon0 + np.degrees(np.asarray(east) / (r * np.cos(np.radians(lat0))))
    return lat, lon
