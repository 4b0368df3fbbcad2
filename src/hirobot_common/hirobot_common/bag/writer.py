"""Write rosbag2-compatible MCAP bags (see the package docstring for the format)."""

from __future__ import annotations

import os
import pathlib
import time

import yaml
from mcap.writer import CompressionType, Writer

from .msgdef import full_definition, type_hash

PROFILE = "ros2"
LIBRARY = "hirobot bag writer (rosbag2 storage mcap compatible)"
METADATA_VERSION = 9
COMPRESSION = {"none": CompressionType.NONE, "zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}


def metadata_dict(files: list[dict], topics: list[dict], compression: str, custom: dict | None = None) -> dict:
    """The metadata.yaml content of a bag. ``files``: {path, start_ns, end_ns, count}; ``topics``:
    {name, type, qos (list of dicts), type_hash, count}."""
    start = min((f["start_ns"] for f in files if f["count"]), default=0)
    end = max((f["end_ns"] for f in files if f["count"]), default=0)
    return {
        "rosbag2_bagfile_information": {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": max(0, end - start)},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": sum(f["count"] for f in files),
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": t["name"],
                        "type": t["type"],
                        "serialization_format": "cdr",
                        "offered_qos_profiles": t["qos"],
                        "type_description_hash": t["type_hash"],
                    },
                    "message_count": t["count"],
                }
                for t in topics
            ],
            # Chunk compression is internal to MCAP: rosbag2 reports no bag-level compression for it.
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [f["path"] for f in files],
            "files": [
                {
                    "path": f["path"],
                    "starting_time": {"nanoseconds_since_epoch": f["start_ns"] if f["count"] else 0},
                    "duration": {"nanoseconds": max(0, f["end_ns"] - f["start_ns"]) if f["count"] else 0},
                    "message_count": f["count"],
                }
                for f in files
            ],
            "custom_data": {"recorder": "hirobot", "mcap_chunk_compression": compression, **(custom or {})},
            "ros_distro": "jazzy",
        }
    }


class _PlainDumper(yaml.SafeDumper):
    """No &anchors/*aliases for repeated QoS lists: keep the file as plain as rosbag2's."""

    def ignore_aliases(self, data):
        return True


def dump_yaml(data) -> str:
    return yaml.dump(data, Dumper=_PlainDumper, sort_keys=False)


def write_metadata_yaml(bag_dir: pathlib.Path, metadata: dict) -> None:
    """Write metadata.yaml atomically, so a crash never leaves half a file."""
    tmp = bag_dir / ".metadata.yaml.tmp"
    tmp.write_text(dump_yaml(metadata))
    os.replace(tmp, bag_dir / "metadata.yaml")


class BagWriter:
    """Writes one bag folder. Not thread-safe: call from one thread.

    Messages are buffered into MCAP chunks; a chunk goes to disk when it is full or ``flush_period``
    seconds after its first message, and metadata.yaml is rewritten at each such flush. So a recorder
    killed with SIGKILL loses at most the last ``flush_period`` seconds, and ``reindex`` restores the
    MCAP summary of what is on disk.
    """

    def __init__(self, path: str | os.PathLike, compression: str = "none",
                 chunk_size: int = 4 * 1024 * 1024, flush_period: float = 0.5, overwrite: bool = False,
                 file_name: str | None = None):
        if compression not in COMPRESSION:
            raise ValueError(f"unknown compression {compression!r}; choose one of {sorted(COMPRESSION)}")
        self.dir = pathlib.Path(path)
        if self.dir.exists() and any(self.dir.iterdir()) and not overwrite:
            raise FileExistsError(f"bag folder {self.dir} already exists and is not empty "
                                  "(choose another name, or overwrite)")
        self.dir.mkdir(parents=True, exist_ok=True)
        self.compression = compression
        self.file_name = file_name or f"{self.dir.name}_0.mcap"
        self._stream = open(self.dir / self.file_name, "wb")
        self._mcap = Writer(self._stream, chunk_size=chunk_size, compression=COMPRESSION[compression])
        self._mcap.start(profile=PROFILE, library=LIBRARY)
        self.flush_period = flush_period
        self._topics: dict[str, dict] = {}
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._unflushed_since: float | None = None
        self._start_ns = 0
        self._end_ns = 0
        self._count = 0
        self._flushed = (0, 0, 0)  # count, start_ns, end_ns as of the last flush
        self._closed = False
        self.custom_data: dict[str, str] = {}  # string key/values for metadata.yaml's custom_data

    # -- topics -------------------------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, qos_profiles: list[dict],
                  definition: str | None = None, type_description_hash: str | None = None) -> None:
        """Register a topic once before writing to it. ``definition`` defaults to the installed one."""
        if name in self._channel_ids:
            return
        if type_name not in self._schema_ids:
            text = definition if definition is not None else full_definition(type_name)
            self._schema_ids[type_name] = self._mcap.register_schema(type_name, "ros2msg", text.encode())
        digest = type_description_hash if type_description_hash is not None else type_hash(type_name)
        qos_yaml = dump_yaml(qos_profiles) if qos_profiles else ""
        self._channel_ids[name] = self._mcap.register_channel(
            topic=name, message_encoding="cdr", schema_id=self._schema_ids[type_name],
            metadata={"offered_qos_profiles": qos_yaml, "topic_type_hash": digest},
        )
        self._topics[name] = {"name": name, "type": type_name, "qos": qos_profiles,
                              "type_hash": digest, "count": 0, "flushed": 0}

    @property
    def topics(self) -> dict[str, dict]:
        return self._topics

    # -- messages -----------------------------------------------------------------------------
    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialized message. ``log_time_ns``: receive time, ns since the epoch."""
        if topic not in self._channel_ids:
            raise KeyError(f"topic {topic} was not added to the bag")
        info = self._topics[topic]
        self._mcap.add_message(
            channel_id=self._channel_ids[topic], log_time=log_time_ns, data=data,
            publish_time=publish_time_ns if publish_time_ns is not None else log_time_ns,
            sequence=info["count"],
        )
        info["count"] += 1
        self._start_ns = log_time_ns if self._count == 0 else min(self._start_ns, log_time_ns)
        self._end_ns = max(self._end_ns, log_time_ns)
        self._count += 1
        if self._unflushed_since is None:
            self._unflushed_since = time.monotonic()
        elif time.monotonic() - self._unflushed_since >= self.flush_period:
            self.flush()

    def flush_if_due(self) -> None:
        """Flush if the oldest unflushed message is older than ``flush_period``; call from a timer."""
        if self._unflushed_since is not None and time.monotonic() - self._unflushed_since >= self.flush_period:
            self.flush()

    def flush(self) -> None:
        """Put every buffered message on disk (as a complete chunk) and update metadata.yaml."""
        if self._closed:
            return
        self._mcap.flush()
        os.fsync(self._stream.fileno())
        self._unflushed_since = None
        for info in self._topics.values():
            info["flushed"] = info["count"]
        self._flushed = (self._count, self._start_ns, self._end_ns)
        self._write_metadata(flushed_only=True)

    def _metadata(self, flushed_only: bool) -> dict:
        count, start, end = self._flushed if flushed_only else (self._count, self._start_ns, self._end_ns)
        key = "flushed" if flushed_only else "count"
        topics = [dict(t, count=t[key]) for t in self._topics.values()]
        files = [{"path": self.file_name, "start_ns": start, "end_ns": end, "count": count}]
        return metadata_dict(files, topics, self.compression, self.custom_data)

    def _write_metadata(self, flushed_only: bool) -> None:
        write_metadata_yaml(self.dir, self._metadata(flushed_only))

    @property
    def message_count(self) -> int:
        return self._count

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer) and write the final metadata.yaml."""
        if self._closed:
            return
        # rosbag2's MCAP plugin embeds the bag metadata too, so a lone .mcap file stays self-describing.
        info = dump_yaml(self._metadata(flushed_only=False)["rosbag2_bagfile_information"])
        self._mcap.add_metadata("rosbag2", {"serialized_metadata": info, "ROS_DISTRO": "jazzy"})
        self._mcap.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        self._closed = True
        self._write_metadata(flushed_only=False)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
