"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, id 110) for the mock autopilot: prompt answers, no files.

Clients probe FTP first (MAVProxy for parameters, QGroundControl and MAVSDK for component metadata)
and wait for a time-out when nobody answers. This server answers every request at once, the way PX4's
mavlink_ftp.cpp answers for a file that does not exist, so they fall back to PARAM_REQUEST_LIST etc.
- Payload (https://mavlink.io/en/services/ftp.html): seq_number u16, session u8, opcode u8, size u8,
  req_opcode u8, burst_complete u8, padding u8, offset u32, data[239]; little-endian.
- Reply: seq_number + 1, opcode ACK (128) or NAK (129), req_opcode = the request's opcode.
  A NAK carries the error code in data[0] (size 1). PX4 turns errno ENOENT into FileNotFound (10).
- TerminateSession and ResetSessions are ACKed (nothing is open); opening or listing anything is
  FileNotFound; reads on a session are InvalidSession; writes are FileProtected; unknown opcodes
  are UnknownCommand.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum

PAYLOAD_LEN = 251
HEADER = struct.Struct("<HBBBBBBI")  # 12 bytes
DATA_LEN = PAYLOAD_LEN - HEADER.size  # 239


class Op(IntEnum):
    NONE = 0
    TERMINATE_SESSION = 1
    RESET_SESSIONS = 2
    LIST_DIRECTORY = 3
    OPEN_FILE_RO = 4
    READ_FILE = 5
    CREATE_FILE = 6
    WRITE_FILE = 7
    REMOVE_FILE = 8
    CREATE_DIRECTORY = 9
    REMOVE_DIRECTORY = 10
    OPEN_FILE_WO = 11
    TRUNCATE_FILE = 12
    RENAME = 13
    CALC_FILE_CRC32 = 14
    BURST_READ_FILE = 15
    ACK = 128
    NAK = 129


class Err(IntEnum):
    NONE = 0
    FAIL = 1
    FAIL_ERRNO = 2
    INVALID_DATA_SIZE = 3
    INVALID_SESSION = 4
    NO_SESSIONS_AVAILABLE = 5
    EOF = 6
    UNKNOWN_COMMAND = 7
    FILE_EXISTS = 8
    FILE_PROTECTED = 9
    FILE_NOT_FOUND = 10


class FtpError(ValueError):
    """A payload that is not an FTP request (wrong length); it gets no answer."""


@dataclass(frozen=True)
class Packet:
    seq_number: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    burst_complete: int
    offset: int
    data: bytes  # the first `size` bytes of the data field (clamped to the field)

    @property
    def path(self) -> str:
        return self.data.split(b"\x00", 1)[0].decode("utf-8", errors="replace")


def decode(payload: bytes | list[int]) -> Packet:
    raw = bytes(payload)
    if len(raw) < HEADER.size:
        raise FtpError(f"FTP payload of {len(raw)} bytes is shorter than its {HEADER.size}-byte header")
    seq, session, opcode, size, req_opcode, burst, _pad, offset = HEADER.unpack_from(raw)
    data = raw[HEADER.size : HEADER.size + min(size, DATA_LEN)]
    return Packet(seq, session, opcode, size, req_opcode, burst, offset, data)


def encode(p: Packet) -> list[int]:
    """Packet -> the 251 payload bytes of FILE_TRANSFER_PROTOCOL (as a list, as pymavlink wants)."""
    data = p.data[:DATA_LEN]
    raw = (
        HEADER.pack(
            p.seq_number & 0xFFFF,
            p.session,
            p.opcode,
            len(data),
            p.req_opcode,
            p.burst_complete,
            0,
            p.offset & 0xFFFFFFFF,
        )
        + data
    )
    return list(raw.ljust(PAYLOAD_LEN, b"\x00"))


_READS = {Op.READ_FILE, Op.BURST_READ_FILE, Op.WRITE_FILE, Op.TRUNCATE_FILE}
_NOT_FOUND = {Op.OPEN_FILE_RO, Op.LIST_DIRECTORY, Op.CALC_FILE_CRC32, Op.REMOVE_FILE, Op.REMOVE_DIRECTORY, Op.RENAME}
_PROTECTED = {Op.CREATE_FILE, Op.CREATE_DIRECTORY, Op.OPEN_FILE_WO}


def answer(request: Packet) -> Packet:
    """The reply PX4 would give on an autopilot without the requested file."""
    if request.opcode in (Op.TERMINATE_SESSION, Op.RESET_SESSIONS):
        return _reply(request, Op.ACK, b"")
    if request.opcode in _NOT_FOUND:
        err = Err.FILE_NOT_FOUND
    elif request.opcode in _READS:
        err = Err.INVALID_SESSION  # no session was ever opened
    elif request.opcode in _PROTECTED:
        err = Err.FILE_PROTECTED
    else:
        err = Err.UNKNOWN_COMMAND
    return _reply(request, Op.NAK, bytes([err]))


def _reply(request: Packet, opcode: Op, data: bytes) -> Packet:
    return Packet(
        (request.seq_number + 1) & 0xFFFF, request.session, int(opcode), len(data), request.opcode, 0, 0, data
    )
