#!/usr/bin/env python3
"""Independent reader check of a kprl MCAP recording (used by tests/record_replay.rs).

Reads FILE with the `mcap` package from PyPI (not kprl's reader) and prints one JSON object:
per-channel schema name/encoding, message encoding, message count, first/last log_time,
whether log times are non-decreasing in file order, plus the metadata records and a list of
problems found while decoding messages, and every `/can/frames` message decoded (`can`: when,
step, and its frames as [t_ns, id, rtr, data hex, sender]). With --truncated the file may lack its summary and
footer (a killed run): records are streamed until the torn tail.

`protobuf` channels (the Foxglove SDK's schemas: images, annotations, pose) are decoded with
the `protobuf` package from the descriptor in the file's own schema record; `json` channels
(kprl's messages, and every channel of files written before the SDK schemas, images base64)
as JSON.

Exit 3 when the `mcap` or `protobuf` package is missing (the caller skips with a message).
"""
import base64
import json
import sys

try:
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message, Metadata, Schema
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
except ImportError as e:
    print(f"python packages `mcap` and `protobuf` are needed (pip install mcap protobuf): {e}", file=sys.stderr)
    sys.exit(3)


_proto_classes = {}


def proto_class(sc):
    """The message class of a `protobuf` schema record (its data: a FileDescriptorSet)."""
    if sc.id not in _proto_classes:
        fds = descriptor_pb2.FileDescriptorSet.FromString(sc.data)
        pool = descriptor_pool.DescriptorPool()
        todo = list(fds.file)
        while todo:  # dependencies first, whatever order the set lists them in
            added = [fd for fd in todo if all(pool_has(pool, d) for d in fd.dependency)]
            if not added:
                raise ValueError(f"schema {sc.name}: unresolved dependencies")
            for fd in added:
                pool.Add(fd)
                todo.remove(fd)
        _proto_classes[sc.id] = message_factory.GetMessageClass(pool.FindMessageTypeByName(sc.name))
    return _proto_classes[sc.id]


def pool_has(pool, name):
    try:
        pool.FindFileByName(name)
        return True
    except KeyError:
        return False


def body_of(ch, sc, data):
    """The message as a dict with the fields checked below (JSON and protobuf alike)."""
    if ch.message_encoding == "json":
        body = json.loads(data)
        if "data" in body and isinstance(body["data"], str):
            body["data"] = base64.b64decode(body["data"])
        return body
    if ch.message_encoding != "protobuf" or sc is None or sc.encoding != "protobuf":
        raise ValueError(f"message encoding {ch.message_encoding!r}")
    m = proto_class(sc).FromString(data)
    body = {}
    if sc.name == "foxglove.RawImage":
        body = {"encoding": m.encoding, "width": m.width, "height": m.height, "data": m.data}
    elif sc.name == "foxglove.ImageAnnotations":
        body = {"points": [{"type": p.type, "n": len(p.points)} for p in m.points]}
    if hasattr(m, "timestamp"):
        body["timestamp"] = {"sec": m.timestamp.seconds, "nsec": m.timestamp.nanos}
    return body


def main():
    path = sys.argv[1]
    truncated = "--truncated" in sys.argv[2:]
    out = {"channels": {}, "metadata": {}, "problems": [], "summary": None, "stream_error": None, "can": []}
    schemas, channels = {}, {}
    last_t = {}
    by_seq = {}

    def on_message(ch, sc, msg):
        topic = ch.topic
        c = out["channels"].setdefault(
            topic,
            {
                "schema": sc.name if sc else None,
                "schema_encoding": sc.encoding if sc else None,
                "encoding": ch.message_encoding,
                "count": 0,
                "first_log_time": msg.log_time,
                "last_log_time": msg.log_time,
                "monotonic": True,
            },
        )
        c["count"] += 1
        if msg.log_time < last_t.get(topic, 0):
            c["monotonic"] = False
        last_t[topic] = msg.log_time
        c["first_log_time"] = min(c["first_log_time"], msg.log_time)
        c["last_log_time"] = max(c["last_log_time"], msg.log_time)
        try:
            body = body_of(ch, sc, msg.data)
        except Exception as e:
            out["problems"].append(f"{topic} seq {msg.sequence}: cannot decode ({ch.message_encoding}): {e}")
            return
        if topic in ("/camera/image", "/goal/image"):
            data = body["data"]
            if body["encoding"] != "rgb8" or len(data) != body["width"] * body["height"] * 3:
                out["problems"].append(f"{topic} seq {msg.sequence}: bad image")
            ts = body["timestamp"]["sec"] * 10**9 + body["timestamp"]["nsec"]
            if ts != msg.log_time:
                out["problems"].append(f"{topic} seq {msg.sequence}: timestamp != log_time")
        if topic in ("/camera/image", "/policy", "/latency", "/base/command", "/base/feedback", "/sim/pose"):
            by_seq.setdefault(msg.sequence, {})[topic] = msg.log_time
        if topic == "/policy":
            if len(body["logits"]) != 3 or body["action"] not in ("forward", "left", "right"):
                out["problems"].append(f"/policy seq {msg.sequence}: bad body")
        if topic == "/can/frames":
            frames = []
            for f in body["frames"]:
                d = f["data"]
                if len(d) % 2 or len(d) > 16 or any(ch not in "0123456789abcdef" for ch in d):
                    out["problems"].append(f"/can/frames: bad data {d!r}")
                frames.append([f["t_ns"], f["id"], f["rtr"], d, f["sender"]])
            out["can"].append({"when": body.get("when"), "step": body["step"], "episode": body["episode"], "frames": frames})
        if topic == "/camera/annotations":
            if not body["points"] or body["points"][0]["type"] != 1:
                out["problems"].append(f"/camera/annotations seq {msg.sequence}: no keypoints")

    with open(path, "rb") as f:
        if not truncated:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                out["problems"].append("no summary section")
            else:
                st = summary.statistics
                out["summary"] = {
                    "message_count": st.message_count,
                    "chunk_count": st.chunk_count,
                    "channel_message_counts": {
                        summary.channels[cid].topic: n for cid, n in st.channel_message_counts.items()
                    },
                }
            for m in reader.iter_metadata():
                out["metadata"][m.name] = dict(m.metadata)
            for sc, ch, msg in reader.iter_messages(log_time_order=False):
                on_message(ch, sc, msg)
        else:
            try:
                for rec in StreamReader(f, skip_magic=False).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Metadata):
                        out["metadata"][rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Message):
                        ch = channels[rec.channel_id]
                        on_message(ch, schemas.get(ch.schema_id), rec)
            except Exception as e:  # the torn tail of a killed run
                out["stream_error"] = f"{type(e).__name__}: {e}"

    # All per-step channels of one step carry the same log time (the capture time t0).
    for seq, topics in by_seq.items():
        if len(set(topics.values())) != 1:
            out["problems"].append(f"seq {seq}: per-step channels disagree on log_time")
    out["steps_with_all_channels"] = sum(1 for t in by_seq.values() if "/camera/image" in t and "/policy" in t)
    print(json.dumps(out, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
