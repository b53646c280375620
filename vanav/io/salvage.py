"""Reading what is intact of a truncated bag (ROS1 ``.bag`` or MCAP), record by record.

A recording cut short (power loss, full disk) lacks the index that readers seek by. These
scanners walk the records from the start instead and stop at the first incomplete one; the
result quacks like the part of rosbags' ``AnyReader`` that :func:`vanav.io.bag.read_bag` uses,
and says at which byte the intact part ends.
"""

from __future__ import annotations

import bz2
import struct
from dataclasses import dataclass
from pathlib import Path

from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

__all__ = ["SalvagedBag", "salvage"]


@dataclass(frozen=True)
class _Conn:
    id: int
    topic: str
    msgtype: str
    digest: str = ""


class SalvagedBag:
    """The intact messages of a truncated bag, in file order."""

    def __init__(self, path: Path, is2: bool, typestore, conns: dict, msgs: list, end: int, size: int):
        self.path, self.is2, self.typestore = path, is2, typestore
        self.connections = list(conns.values())
        self._msgs = msgs  # (conn id, log time ns, raw bytes)
        self.end, self.size = end, size

    def messages(self, connections=None):
        ids = None if connections is None else {c.id for c in connections}
        by_id = {c.id: c for c in self.connections}
        for cid, t, raw in self._msgs:
            if ids is None or cid in ids:
                yield by_id[cid], t, raw

    def deserialize(self, raw, msgtype):
        if self.is2:
            return self.typestore.deserialize_cdr(raw, msgtype)
        return self.typestore.deserialize_ros1(raw, msgtype)

    def close(self):
        pass

    def __len__(self):
        return len(self._msgs)


def _ros1_fields(header: bytes) -> dict:
    out, i = {}, 0
    while i + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, i)
        field = header[i + 4:i + 4 + n]
        name, _, value = field.partition(b"=")
        out[name.decode()] = value
        i += 4 + n
    return out


def _ros1_records(buf: bytes, start: int, limit: int):
    """Yield (op, fields, data, end offset, complete) of the records from ``start``; the last one
    may be cut short (``complete`` False, ``data`` what there is) and ends the iteration."""
    i = start
    while i + 4 <= limit:
        (hl,) = struct.unpack_from("<I", buf, i)
        if i + 4 + hl + 4 > limit:
            return
        fields = _ros1_fields(buf[i + 4:i + 4 + hl])
        (dl,) = struct.unpack_from("<I", buf, i + 4 + hl)
        d0 = i + 8 + hl
        if d0 + dl > limit:
            yield fields.get("op", b"\0")[0], fields, buf[d0:limit], limit, False
            return
        yield fields.get("op", b"\0")[0], fields, buf[d0:d0 + dl], d0 + dl, True
        i = d0 + dl


def _salvage_ros1(path: Path, typestore) -> SalvagedBag:
    buf = path.read_bytes()
    magic = b"#ROSBAG V2.0\n"
    if not buf.startswith(magic):
        raise ValueError("not a ROS1 bag (no #ROSBAG V2.0 magic)")
    conns, msgs, end = {}, [], len(magic)

    def take(op, fields, data):
        if op == 0x07:
            cid = struct.unpack("<I", fields["conn"])[0]
            info = _ros1_fields(data)
            msgtype = info.get("type", b"").decode()
            pkg, _, name = msgtype.partition("/")
            conns[cid] = _Conn(cid, fields["topic"].decode(), f"{pkg}/msg/{name}", info.get("md5sum", b"").decode())
        elif op == 0x02:
            cid = struct.unpack("<I", fields["conn"])[0]
            sec, nsec = struct.unpack("<II", fields["time"])
            msgs.append((cid, sec * 1_000_000_000 + nsec, bytes(data)))

    for op, fields, data, stop, complete in _ros1_records(buf, len(magic), len(buf)):
        if op == 0x05:  # chunk: inner records, maybe compressed
            comp = fields.get("compression", b"none").decode()
            if comp != "none" and not complete:
                break  # a cut compressed chunk cannot be opened
            if comp == "bz2":
                data = bz2.decompress(data)
            elif comp == "lz4":
                from lz4.frame import decompress  # an optional package, needed only for lz4 chunks

                data = decompress(data)
            inner_end = 0
            for iop, ifields, idata, istop, icomplete in _ros1_records(data, 0, len(data)):
                if not icomplete:
                    break
                take(iop, ifields, idata)
                inner_end = istop
            if not complete:
                end = stop - len(data) + inner_end
                break
        elif complete:
            take(op, fields, data)
        else:
            break
        end = stop
    return SalvagedBag(path, False, typestore, conns, msgs, end, len(buf))


def _mcap_str(b: bytes, i: int):
    (n,) = struct.unpack_from("<I", b, i)
    return b[i + 4:i + 4 + n].decode(), i + 4 + n


def _salvage_mcap(path: Path, typestore) -> SalvagedBag:
    buf = path.read_bytes()
    magic = b"\x89MCAP0\r\n"
    if not buf.startswith(magic):
        raise ValueError("not an MCAP file (no magic)")
    schemas, conns, msgs = {}, {}, []

    partial = []

    def records(b: bytes, start: int, limit: int):
        i = start
        while i + 9 <= limit:
            op = b[i]
            (n,) = struct.unpack_from("<Q", b, i + 1)
            if i + 9 + n > limit:
                partial.append((op, b[i + 9:limit], i))
                return
            yield op, b[i + 9:i + 9 + n], i + 9 + n
            i += 9 + n

    def take(op, c):
        if op == 0x03:  # schema
            (sid,) = struct.unpack_from("<H", c, 0)
            name, _ = _mcap_str(c, 2)
            schemas[sid] = name
        elif op == 0x04:  # channel
            cid, sid = struct.unpack_from("<HH", c, 0)
            topic, _ = _mcap_str(c, 4)
            conns[cid] = _Conn(cid, topic, schemas.get(sid, ""))
        elif op == 0x05:  # message
            cid, _, log_time, _ = struct.unpack_from("<HIQQ", c, 0)
            msgs.append((cid, log_time, bytes(c[22:])))

    end = len(magic)
    for op, content, stop in records(buf, len(magic), len(buf)):
        if op == 0x06:  # chunk
            _, _, usize, _ = struct.unpack_from("<QQQI", content, 0)
            comp, j = _mcap_str(content, 28)
            (rl,) = struct.unpack_from("<Q", content, j)
            data = DECOMPRESSORS[comp](content[j + 8:j + 8 + rl], usize)
            for iop, ic, _ in records(data, 0, len(data)):
                take(iop, ic)
        elif op == 0x02:  # footer-adjacent data end
            end = stop
            break
        else:
            take(op, content)
        end = stop
    if partial and partial[0][0] == 0x06:  # a cut chunk: its intact records, if uncompressed
        _, content, _ = partial[0]
        try:
            comp, j = _mcap_str(content, 28)
            if comp == "":
                data = content[j + 8:]
                for iop, ic, istop in records(data, 0, len(data)):
                    take(iop, ic)
                    end = partial[0][2] + 9 + j + 8 + istop
        except struct.error:
            pass
    return SalvagedBag(path, True, typestore, conns, msgs, end, len(buf))


def salvage(path: Path, typestore_for) -> SalvagedBag:
    """Scan a truncated ``.bag``, ``.mcap`` or ROS2 folder holding one ``.mcap``."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("*.mcap"))
        if len(files) != 1:
            raise ValueError("only a ROS2 bag with one MCAP file can be salvaged")
        return _salvage_mcap(files[0], typestore_for(2))
    if path.suffix == ".bag":
        return _salvage_ros1(path, typestore_for(1))
    if path.suffix == ".mcap":
        return _salvage_mcap(path, typestore_for(2))
    raise ValueError(f"cannot salvage a {path.suffix or 'folder'} bag")
