"""Reader for ROS 2 MCAP recordings: RAW/*.mcap and RAW/subject{N}_{food}/*.mcap (stages.common.raw.scan finds them), one
trial per file.

Topics come from stages/common/raw/topics.toml, overridable by params["topics"]. Participant, food and trial come from the
metadata record "acqlib_trial" (keys participant, food, trial), else from the file name subject{N}_{food}/{trial}.mcap.

Reading streams: the indexed reader (mcap.reader.make_reader, chunk CRCs validated) yields raw messages in log-time
order one chunk at a time; only the pose, wrench, tf_static and camera-info messages and the first colour and first
depth image are decoded in full (mcap_ros2 DecoderFactory). Every later image is decoded only as far as its header
and size (the ImageHead prefix type, see ros2_msgdefs), so its pixels are never parsed. A file without a summary
(truncated recording) is read by a linear scan (mcap.stream_reader.StreamReader) up to the first unreadable record.
Poses and wrenches are sorted by header stamp (as the paper's CSV export merged them); stamps become UNIX seconds as
sec + nanosec * 1e-9.

Problems (raw_problems rules; the ingest stage turns fatal ones into exclusions):
  mcap_unreadable        not an MCAP file / header unreadable                       fatal
  mcap_truncated         summary missing, read by linear scan (value: how far)      not fatal (data before the cut kept)
  mcap_chunk_crc         a chunk fails its CRC or does not decompress               fatal (the data has a hole)
  mcap_missing_topic     a required topic has no message                            fatal
  mcap_unknown_encoding  a required topic's message/schema encoding is not cdr/ros2msg   fatal
  mcap_unexpected_type   a required topic carries a type the reader does not know   fatal
  mcap_decode_error      messages that did not decode (count, first error)          not fatal (fatal via missing topic)
  mcap_pose_frame        fork-tip poses whose parent frame is not world_frame       fatal
  mcap_image_size        images whose size differs from the CameraInfo's            fatal
  mcap_image_encoding    first image in an unsupported pixel encoding               fatal
  mcap_no_metadata       no acqlib_trial metadata and a file name that does not parse  fatal
"""
from __future__ import annotations

import contextlib
import io
import re
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2._dynamic import generate_dynamic
from mcap_ros2.decoder import DecoderFactory

from pipeline import fs
from stages.common.raw import ros2_msgdefs
from stages.common.raw.csv_layout import encode_png, image_header

TOPICS_FILE = Path(__file__).with_name("topics.toml")
DATA_FILES = ("topics.toml",)   # read by this module: the code hash of the stages reading recordings covers it
METADATA_NAME = "acqlib_trial"
REQUIRED = ("pose", "wrench", "tf_static", "colour", "depth", "camera_info")
TYPES = {  # role -> accepted schema types (short form)
    "pose": {"geometry_msgs/PoseStamped", "tf2_msgs/TFMessage"},
    "wrench": {"geometry_msgs/WrenchStamped"},
    "tf_static": {"tf2_msgs/TFMessage"},
    "colour": {"sensor_msgs/Image", "sensor_msgs/CompressedImage"},
    "depth": {"sensor_msgs/Image"},
    "camera_info": {"sensor_msgs/CameraInfo"},
}
FILE_NAME = re.compile(r"(?:^|/)subject(\d{1,9})_([^/]+)/(\d{1,9})\.mcap$", re.IGNORECASE | re.ASCII)
COLS = {
    "raw_poses": ["t", "x", "y", "z", "qx", "qy", "qz", "qw"],
    "raw_wrenches": ["t", "fx", "fy", "fz", "tx", "ty", "tz"],
    "raw_static": ["parent", "child", "x", "y", "z", "qx", "qy", "qz", "qw"],
    "raw_camera": ["frame_id", "width", "height", "fx", "fy", "cx", "cy"],
    "raw_images": ["kind", "stamp", "t", "ref", "encoded", "width", "height", "error"],
    "raw_problems": ["file", "rule", "value", "fatal"],
}
_HEAD_DECODER = generate_dynamic(ros2_msgdefs.IMAGE_HEAD_TYPE, ros2_msgdefs.msgdef(ros2_msgdefs.IMAGE_HEAD_TYPE))[
    ros2_msgdefs.IMAGE_HEAD_TYPE]


def topic_map(overrides: dict | None = None) -> dict:
    with open(TOPICS_FILE, "rb") as f:
        tp = tomllib.load(f)
    tp.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return tp


# ---------------------------------------------------------------------------------------------------------- discover
def _metadata(path: Path) -> dict | None:
    """The acqlib_trial metadata record: via the summary's index, else by scanning records without decompressing."""
    try:
        with path.open("rb") as f:
            reader = make_reader(f)
            try:
                summary = reader.get_summary()
            except Exception:  # noqa: BLE001 - a truncated file has no readable footer
                summary = None
            if summary is not None:
                for m in reader.iter_metadata():
                    if m.name == METADATA_NAME:
                        return dict(m.metadata)
                return None
            f.seek(0)
            for rec in StreamReader(f, emit_chunks=True).records:
                if isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                    return dict(rec.metadata)
    except Exception:  # noqa: BLE001 - unreadable files are reported by read()
        return None
    return None


def _identity(path: Path, rel: str) -> dict:
    """participant, food_raw, trial: from the metadata record, else the file name, else trial -1 (unidentified).
    A path that is not a regular file is never opened (a FIFO would block): its name alone identifies it."""
    from stages.common.raw import is_regular
    meta = _metadata(path) if is_regular(path) else None
    try:
        if meta is not None:
            ident = {"participant": int(meta["participant"]), "food_raw": str(meta["food"]),
                     "trial": int(meta["trial"])}
            if 0 <= ident["participant"] < 10 ** 9 and 0 <= ident["trial"] < 10 ** 9:  # fits integer columns
                return ident
    except (KeyError, ValueError, TypeError):
        pass
    m = FILE_NAME.search(rel)
    if m:
        return {"participant": int(m.group(1)), "food_raw": m.group(2), "trial": int(m.group(3))}
    return {"participant": -1, "food_raw": Path(rel).parent.name or "unknown", "trial": -1}


def sources(raw_dir, rels: list[str]) -> list[dict]:
    """One source per MCAP file (paths relative to raw_dir, as stages.common.raw.scan lists them)."""
    raw_dir = fs.resolve(raw_dir)
    found = []
    for rel in rels:
        path = raw_dir / rel
        ident = _identity(path, rel)
        tid = f"subject{ident['participant']}_{ident['food_raw']}/{ident['trial']}"
        if ident["trial"] < 0:
            tid = rel  # unidentifiable: keep the file's own name so it still shows up (and is excluded)
        found.append({"trial_id": tid, **ident, "source": "mcap", "path": rel, "root": str(raw_dir),
                      "file": str(path)})
    return found


def discover(raw_dir) -> list[dict]:
    """The MCAP trials of raw_dir (the documented places only, see stages.common.raw.scan)."""
    from stages.common.raw import scan
    return sources(raw_dir, scan(raw_dir)["mcap"])


# -------------------------------------------------------------------------------------------------------------- read
class _Problems(list):
    def add(self, file, rule, value="", fatal=True):
        self.append({"file": str(file), "rule": rule, "value": str(value)[:300], "fatal": bool(fatal)})


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _stamp_s(ns: np.ndarray) -> np.ndarray:
    """ns -> UNIX s as sec + nanosec * 1e-9, which gives back exactly the float a writer split into sec/nanosec."""
    ns = np.asarray(ns, dtype=np.int64)
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000).astype(np.float64) * 1e-9


def _image_pixels(msg, kind: str) -> tuple[np.ndarray | None, str]:
    """A decoded sensor_msgs Image (raw pixels) -> (BGR uint8 or uint16 mm image, error)."""
    enc, h, w, step = msg.encoding, int(msg.height), int(msg.width), int(msg.step)
    table = {"rgb8": (np.uint8, 3, cv2.COLOR_RGB2BGR), "bgr8": (np.uint8, 3, None),
             "rgba8": (np.uint8, 4, cv2.COLOR_RGBA2BGR), "bgra8": (np.uint8, 4, cv2.COLOR_BGRA2BGR),
             "mono8": (np.uint8, 1, cv2.COLOR_GRAY2BGR), "16UC1": (np.uint16, 1, None),
             "mono16": (np.uint16, 1, None), "32FC1": (np.float32, 1, None)}
    if enc not in table or (kind == "depth") != (enc in ("16UC1", "mono16", "32FC1")):
        return None, f"unsupported {kind} encoding {enc!r}"
    dtype, ch, conv = table[enc]
    row = w * ch * np.dtype(dtype).itemsize
    if step < row or len(msg.data) < step * h:
        return None, f"data {len(msg.data)} bytes, expected {h} rows of step {step} >= {row}"
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    rows = np.frombuffer(msg.data, np.uint8, count=step * h).reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(dtype)
    img = img[:, :, 0] if ch == 1 and conv is None else img
    if enc == "32FC1":  # metres -> mm, no reading -> 0
        img = np.where(np.isfinite(img) & (img > 0), np.rint(img * 1000.0), 0).clip(0, 65535).astype(np.uint16)
    elif conv is not None:
        img = cv2.cvtColor(img, conv)
    return img, ""


class _Collector:
    """Accumulates one trial's messages; what to decode is decided per message, from its channel."""

    def __init__(self, tp: dict, file: str, problems: _Problems):
        self.tp, self.file, self.problems = tp, file, problems
        self.role = {tp[r]: r for r in REQUIRED if tp.get(r)}
        self.factory = DecoderFactory()
        self.decoders: dict[int, object] = {}
        self.bad_channels: dict[int, str] = {}   # channel id -> why it is skipped
        self.decode_errors: dict[str, list] = {}
        self.poses, self.wrenches, self.static, self.camera = [], [], [], None
        self.images = {"rgb": [], "depth": []}   # [stamp ns, log_time, topic, width, height]
        self.first: dict[str, tuple] = {}        # kind -> (stamp, log_time, schema, channel, message) of the earliest
        self.seen = {r: 0 for r in REQUIRED}
        self.wrong_frame: list[str] = []         # frame ids of fork-tip poses not in the world frame
        self.count = 0

    def _check_channel(self, schema: Schema | None, channel: Channel, role: str) -> bool:
        if channel.id in self.bad_channels:
            return False
        why = None
        if channel.message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
            enc = f"message {channel.message_encoding!r}, schema {schema.encoding if schema else None!r}"
            why = ("mcap_unknown_encoding", f"{channel.topic}: {enc}")
        elif ros2_msgdefs.short_name(schema.name) not in TYPES[role]:
            why = ("mcap_unexpected_type", f"{channel.topic}: {schema.name}, expected {sorted(TYPES[role])}")
        if why:
            self.bad_channels[channel.id] = why[0]
            self.problems.add(self.file, why[0], why[1], fatal=True)
            return False
        return True

    def _decoder(self, schema, channel):
        """The channel's decoder, built once (the schema parser prints to stderr on a corrupt schema: muted)."""
        if channel.id not in self.decoders:
            try:
                with contextlib.redirect_stderr(io.StringIO()):
                    self.decoders[channel.id] = self.factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # noqa: BLE001 - a corrupt schema: remembered, so it is parsed once
                self.decoders[channel.id] = exc
        dec = self.decoders[channel.id]
        if isinstance(dec, Exception):
            raise dec
        return dec

    def _decode(self, schema, channel, message, head_only=False):
        try:
            if head_only:
                return _HEAD_DECODER(message.data)
            return self._decoder(schema, channel)(message.data)
        except Exception as exc:  # noqa: BLE001 - a malformed message is counted, not raised
            self.decode_errors.setdefault(channel.topic, []).append(f"{type(exc).__name__}: {exc}")
            return None

    def add(self, schema: Schema | None, channel: Channel, message: Message):
        self.count += 1
        role = self.role.get(channel.topic)
        if role is None or not self._check_channel(schema, channel, role):
            return
        if role in ("colour", "depth"):
            kind = "rgb" if role == "colour" else "depth"
            compressed = ros2_msgdefs.short_name(schema.name) == "sensor_msgs/CompressedImage"
            # Header (and size) only: the pixels are decoded later for the earliest image of each kind alone.
            head = self._decode(schema, channel, message, head_only=not compressed)
            if head is None:
                return
            stamp = _stamp_ns(head.header)
            w, h = (0, 0) if compressed else (int(head.width), int(head.height))
            self.images[kind].append([stamp, message.log_time, channel.topic, w, h])
            best = self.first.get(kind)
            if best is None or (stamp, message.log_time) < best[:2]:
                self.first[kind] = (stamp, message.log_time, schema, channel, message)
            self.seen[role] += 1
            return
        if role == "camera_info" and self.camera is not None:
            self.seen[role] += 1
            return  # only the first CameraInfo is used
        msg = self._decode(schema, channel, message)
        if msg is None:
            return
        self.seen[role] += 1
        if role == "pose":
            if hasattr(msg, "transforms"):  # poses on /tf: the fork tip's transforms only
                found = [(tr.header, tr.transform.translation, tr.transform.rotation) for tr in msg.transforms
                         if tr.child_frame_id == self.tp["fork_tip_frame"]]
            else:
                found = [(msg.header, msg.pose.position, msg.pose.orientation)]
            for header, p, q in found:
                if header.frame_id != self.tp["world_frame"]:   # no TF tree here: a pose must be in the world
                    self.wrong_frame.append(header.frame_id)
                    continue
                self.poses.append((_stamp_ns(header), p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif role == "wrench":
            f, t = msg.wrench.force, msg.wrench.torque
            self.wrenches.append((_stamp_ns(msg.header), f.x, f.y, f.z, t.x, t.y, t.z))
        elif role == "tf_static":
            for tr in msg.transforms:
                p, q = tr.transform.translation, tr.transform.rotation
                self.static.append((tr.header.frame_id, tr.child_frame_id, p.x, p.y, p.z, q.x, q.y, q.z, q.w))
        elif role == "camera_info":
            k = list(msg.k)
            self.camera = {"frame_id": msg.header.frame_id, "width": int(msg.width), "height": int(msg.height),
                           "fx": float(k[0]), "fy": float(k[4]), "cx": float(k[2]), "cy": float(k[5])}

    def tables(self) -> dict[str, pd.DataFrame]:
        out = {}
        poses = pd.DataFrame(self.poses, columns=["ns"] + COLS["raw_poses"][1:])
        wr = pd.DataFrame(self.wrenches, columns=["ns"] + COLS["raw_wrenches"][1:])
        for name, df in (("raw_poses", poses), ("raw_wrenches", wr)):
            df = df.sort_values("ns", kind="stable")   # by header stamp, as the paper's CSV export merged them
            df.insert(0, "t", _stamp_s(df.pop("ns").to_numpy(dtype=np.int64)))
            out[name] = df.astype("float64").reset_index(drop=True)
        static = pd.DataFrame(self.static, columns=COLS["raw_static"])
        # /tf_static may be recorded more than once (latched, one message per publisher): first occurrence wins.
        out["raw_static"] = static.drop_duplicates(["parent", "child"], keep="first").reset_index(drop=True)
        out["raw_camera"] = pd.DataFrame([self.camera] if self.camera else [], columns=COLS["raw_camera"])
        out["raw_images"] = self._image_table()
        for topic, errs in self.decode_errors.items():
            self.problems.add(self.file, "mcap_decode_error", f"{topic}: {len(errs)} messages, first: {errs[0]}",
                              fatal=False)
        for role in REQUIRED:
            topic = self.tp.get(role)
            if self.seen[role] == 0 and not self._reported(topic):
                self.problems.add(self.file, "mcap_missing_topic", f"{role}: {topic!r}", fatal=True)
        if self.wrong_frame:
            self.problems.add(self.file, "mcap_pose_frame",
                              f"{len(self.wrong_frame)} fork-tip poses in frame {self.wrong_frame[0]!r}, "
                              f"expected {self.tp['world_frame']!r}", fatal=True)
        elif self.seen["pose"] and not self.poses:
            self.problems.add(self.file, "mcap_missing_topic",
                              f"pose: no {self.tp['fork_tip_frame']!r} transform on {self.tp['pose']}", fatal=True)
        return out

    def _reported(self, topic) -> bool:
        """Whether the topic's channel was already reported (encoding/type), so it is not also called missing."""
        return any(p["value"].startswith(f"{topic}:") for p in self.problems
                   if p["rule"] in ("mcap_unknown_encoding", "mcap_unexpected_type"))

    @staticmethod
    def _first_image(msg, kind: str) -> tuple[bytes | None, tuple[int, int], str]:
        """(encoded bytes, (width, height), error) of a kind's first image message. CompressedImage bytes are kept as
        recorded and checked from their header, as the CSV layout checks its files (first_frame decodes them); raw
        pixels are converted and get a PNG."""
        if msg is None:
            return None, (0, 0), "message does not decode"
        if not hasattr(msg, "encoding"):
            size, err = image_header(bytes(msg.data), kind)
            return (None if err else bytes(msg.data)), size, (f"{err} ({msg.format})" if err else "")
        img, err = _image_pixels(msg, kind)
        if img is None:
            return None, (0, 0), err
        return encode_png(img), (img.shape[1], img.shape[0]), ""

    def _image_table(self) -> pd.DataFrame:
        rows = []
        cam = self.camera
        for kind in ("depth", "rgb"):  # the CSV reader's order: by kind, then stamp
            if not self.images[kind]:
                continue
            arr = sorted(self.images[kind], key=lambda r: (r[0], r[1]))
            stamps = np.array([r[0] for r in arr], dtype=np.int64)
            df = pd.DataFrame({"kind": kind, "stamp": stamps, "t": _stamp_s(stamps),
                               "ref": [f"{r[2]}@{r[1]}" for r in arr], "encoded": None,
                               "width": np.array([r[3] for r in arr], dtype=np.int64),
                               "height": np.array([r[4] for r in arr], dtype=np.int64), "error": ""})
            stamp, log_time, schema, channel, message = self.first[kind]
            msg = self._decode(schema, channel, message)
            encoded, size, err = self._first_image(msg, kind)
            if err:
                df.at[0, "error"] = err
                self.problems.add(self.file, "mcap_image_encoding", f"{channel.topic}@{log_time}: {err}", fatal=True)
            else:
                df.at[0, "encoded"] = encoded
                df.at[0, "width"], df.at[0, "height"] = size
            if cam is not None:
                known = df["width"] > 0
                bad = known & ((df["width"] != cam["width"]) | (df["height"] != cam["height"]))
                if bad.any():
                    size = df["width"].astype(str) + "x" + df["height"].astype(str)
                    df.loc[bad, "error"] = "size " + size[bad] + f" != camera_info {cam['width']}x{cam['height']}"
                    i = int(np.argmax(bad.to_numpy()))
                    self.problems.add(self.file, "mcap_image_size",
                                      f"{int(bad.sum())} {kind} images differ from camera_info "
                                      f"{cam['width']}x{cam['height']}, first {df.at[i, 'ref']}: {size[i]}",
                                      fatal=True)
            rows.append(df)
        if not rows:
            return pd.DataFrame(columns=COLS["raw_images"])
        return pd.concat(rows, ignore_index=True)[COLS["raw_images"]]


def _scan_indexed(reader, col: _Collector) -> str | None:
    """Messages in log-time order; returns the error that stopped the reader (a bad chunk), if any."""
    it = reader.iter_messages(log_time_order=True)
    while True:
        try:
            item = next(it)
        except StopIteration:
            return None
        except Exception as exc:  # noqa: BLE001 - CRC mismatch, zstd error, short chunk
            return f"{type(exc).__name__}: {exc}"
        col.add(*item)


def _scan_linear(f, col: _Collector) -> tuple[str, dict | None]:
    """Records in file order up to the first unreadable one; returns (where it stopped, metadata)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    meta = None
    f.seek(0)
    try:
        for rec in StreamReader(f, validate_crcs=True).records:
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message) and rec.channel_id in channels:
                ch = channels[rec.channel_id]
                col.add(schemas.get(ch.schema_id), ch, rec)
            elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
                meta = dict(rec.metadata)
    except Exception as exc:  # noqa: BLE001 - the cut of a truncated file shows up as any of several errors
        return f"stopped after {col.count} messages at byte {f.tell()}: {type(exc).__name__}: {exc}", meta
    return f"read {col.count} messages to the end", meta


class _NotRegular(Exception):
    pass


def _empty(source: dict) -> dict[str, pd.DataFrame]:
    return {name: pd.DataFrame(columns=cols) for name, cols in COLS.items()}


def read(source: dict, params: dict | None = None) -> dict[str, pd.DataFrame]:
    params = params or {}
    root = fs.path(source["root"])
    path = root / source["path"]
    file = str(path)
    tp = topic_map(params.get("topics"))
    problems = _Problems()
    col = _Collector(tp, file, problems)
    tables = None
    from stages.common.raw import is_regular, not_regular_kind
    try:
        if not is_regular(path):  # a FIFO would block open() forever
            raise _NotRegular(path)
        with path.open("rb") as f:
            reader = make_reader(f, validate_crcs=True)   # raises (-> mcap_unreadable) without the MCAP magic
            reader.get_header()
            try:
                summary = reader.get_summary()
            except Exception:  # noqa: BLE001 - no readable footer/summary: a cut recording
                summary = None
            if summary is None or not summary.chunk_indexes:
                where, _ = _scan_linear(f, col)
                problems.add(file, "mcap_truncated", f"no summary section; linear scan {where}", fatal=False)
            else:
                err = _scan_indexed(reader, col)
                if err:
                    problems.add(file, "mcap_chunk_crc", f"after {col.count} messages: {err}", fatal=True)
        tables = col.tables()
    except _NotRegular:
        problems.add(file, "not_regular_file", not_regular_kind(path), fatal=True)
        tables = _empty(source)
    except Exception as exc:  # noqa: BLE001 - not an MCAP at all (bad magic, empty file, unreadable)
        problems.add(file, "mcap_unreadable", f"{type(exc).__name__}: {exc}", fatal=True)
        tables = _empty(source)
    trial = {k: source[k] for k in ("trial_id", "participant", "food_raw", "trial", "source", "path")}
    if trial["trial"] < 0:
        problems.add(file, "mcap_no_metadata", f"no {METADATA_NAME} metadata and the name does not parse "
                     "(expected subject{N}_{food}/{trial}.mcap)", fatal=True)
    tables["raw_trial"] = pd.DataFrame([trial])
    tables["raw_problems"] = pd.DataFrame(problems, columns=COLS["raw_problems"])
    return {name: tables[name] for name in
            ("raw_trial", "raw_poses", "raw_wrenches", "raw_static", "raw_camera", "raw_images", "raw_problems")}
