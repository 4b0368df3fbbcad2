"""Read rosbag2 MCAP bags (ours or ``ros2 bag record``'s), including ones cut short by a crash."""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import yaml
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from .writer import BagWriter

MCAP_MAGIC = b"\x89MCAP0\r\n"


class BagError(Exception):
    """A bag cannot be read; str(error) says which file and why."""


@dataclass
class TopicInfo:
    name: str
    type: str
    qos: list = field(default_factory=list)   # offered QoS profiles, rosbag2 dicts
    type_hash: str = ""
    definition: str = ""                      # full ros2msg definition from the schema
    count: int = 0


@dataclass
class BagMessage:
    topic: str
    type: str
    data: bytes          # CDR-serialized message
    log_time_ns: int     # receive time at recording, ns since the epoch
    publish_time_ns: int


_YAML_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: ~10x faster on a folder of bags


def _load_yaml(text: str):
    return yaml.load(text, Loader=_YAML_LOADER)


def _mcap_files(path: pathlib.Path) -> list[pathlib.Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise BagError(f"no bag at {path}: not a folder or an .mcap file")
    names = []
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = _load_yaml(meta.read_text())["rosbag2_bagfile_information"]
            names = list(info.get("relative_file_paths") or [])
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"{path} is a {info['storage_identifier']!r} bag; only mcap bags are supported")
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f"{meta} is not a valid rosbag2 metadata file ({exc}); "
                           f"run 'hirobot bag reindex {path}' to rebuild it") from None
    files = [path / n for n in names if (path / n).is_file()] or sorted(path.glob("*.mcap"))
    if not files:
        raise BagError(f"bag {path} holds no .mcap file")
    return files


class BagReader:
    """Reads every MCAP file of a bag in order. Tolerates a truncated tail (a crashed recorder):
    reading stops at the last complete record and :attr:`truncated` says so."""

    def __init__(self, path: str | os.PathLike):
        self.path = pathlib.Path(path)
        self.files = _mcap_files(self.path)
        for f in self.files:
            with open(f, "rb") as fh:
                head = fh.read(len(MCAP_MAGIC))
            if head != MCAP_MAGIC:
                raise BagError(f"{f} is not an MCAP file (bad magic bytes)")
        self.truncated = False
        self.errors: list[str] = []
        self._topics: dict[str, TopicInfo] | None = None

    def _records(self, f: pathlib.Path) -> Iterator:
        with open(f, "rb") as fh:
            reader = StreamReader(fh, skip_magic=False)
            try:
                yield from reader.records
            except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
                self.truncated = True
                self.errors.append(f"{f.name}: stopped at a damaged or truncated record ({type(exc).__name__}: {exc})")
            except Exception as exc:  # noqa: BLE001 - decompression libraries raise their own types
                self.truncated = True
                self.errors.append(f"{f.name}: stopped at an unreadable record ({type(exc).__name__}: {exc})")

    def _scan(self, want: set[str] | None, start_ns: int | None, with_data: bool) -> Iterator[BagMessage]:
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        topics: dict[str, TopicInfo] = {}
        for f in self.files:
            schemas.clear()
            channels.clear()
            for record in self._records(f):
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    if record.topic not in topics:
                        schema = schemas.get(record.schema_id)
                        qos_text = record.metadata.get("offered_qos_profiles", "")
                        try:
                            qos = _load_yaml(qos_text) or [] if qos_text else []
                        except yaml.YAMLError:
                            qos = []
                        topics[record.topic] = TopicInfo(
                            name=record.topic, type=schema.name if schema else "",
                            qos=qos if isinstance(qos, list) else [],
                            type_hash=record.metadata.get("topic_type_hash", ""),
                            definition=schema.data.decode(errors="replace") if schema else "",
                        )
                elif isinstance(record, Message):
                    channel = channels.get(record.channel_id)
                    if channel is None:
                        continue
                    info = topics[channel.topic]
                    info.count += 1
                    if not with_data or (want is not None and channel.topic not in want):
                        continue
                    if start_ns is not None and record.log_time < start_ns:
                        continue
                    yield BagMessage(channel.topic, info.type, record.data, record.log_time, record.publish_time)
        self._topics = topics

    def topics(self) -> dict[str, TopicInfo]:
        """Topic name -> info with message counts, from the MCAP data itself (not metadata.yaml)."""
        if self._topics is None:
            for _ in self._scan(None, None, with_data=False):
                pass
        return self._topics

    def messages(self, topics: Iterable[str] | None = None, start_ns: int | None = None) -> Iterator[BagMessage]:
        """Messages in file order (= receive order), optionally only some topics or from a time on."""
        want = set(topics) if topics is not None else None
        yield from self._scan(want, start_ns, with_data=True)

    def custom_data(self) -> dict:
        """metadata.yaml's custom_data (string key/values), {} if there is none."""
        meta = self.path / "metadata.yaml"
        if not meta.is_file():
            return {}
        info = _load_yaml(meta.read_text())["rosbag2_bagfile_information"]
        return dict(info.get("custom_data") or {})

    def time_range(self) -> tuple[int, int]:
        first = last = None
        for m in self.messages():
            first = m.log_time_ns if first is None else min(first, m.log_time_ns)
            last = m.log_time_ns if last is None else max(last, m.log_time_ns)
        return (first or 0, last or 0)


def reindex(path: str | os.PathLike) -> dict:
    """Rebuild a bag cut short by a crash, like ``ros2 bag reindex``: rewrite its MCAP file with every
    complete message plus summary, indexes and footer, and regenerate metadata.yaml.

    Returns {'messages': n, 'truncated': bool, 'errors': [...]}. The original is replaced only once the
    rewritten file is complete.
    """
    bag_dir = pathlib.Path(path)
    reader = BagReader(bag_dir)
    if len(reader.files) != 1 or reader.files[0].parent != bag_dir:
        raise BagError(f"reindex expects a bag folder with one .mcap file, found {len(reader.files)}")
    src = reader.files[0]
    topics = reader.topics()
    tmp_dir = bag_dir.parent / f".{bag_dir.name}.reindex"
    with BagWriter(tmp_dir, file_name=src.name, overwrite=True, flush_period=float("inf")) as out:
        for info in topics.values():
            out.add_topic(info.name, info.type, info.qos, definition=info.definition,
                          type_description_hash=info.type_hash)
        for msg in reader.messages():
            out.write(msg.topic, msg.data, msg.log_time_ns, msg.publish_time_ns)
        count = out.message_count
    os.replace(tmp_dir / src.name, src)
    os.replace(tmp_dir / "metadata.yaml", bag_dir / "metadata.yaml")
    tmp_dir.rmdir()
    return {"messages": count, "truncated": reader.truncated, "errors": reader.errors}
