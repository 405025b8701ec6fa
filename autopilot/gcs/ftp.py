"""The GCS link's MAVLink FTP (FILE_TRANSFER_PROTOCOL): there is no file system. Every request
is answered at once so that clients stop waiting (MAVProxy otherwise waits ~11 s before the
parameter protocol): ResetSessions gets an ACK, everything else a NAK (``req_opcode`` echoed,
error in data[0]: FileNotFound for requests that name a path, InvalidSession for session
operations, UnknownCommand otherwise). No sockets: the reply goes out through the link.
"""
from __future__ import annotations

import struct

from .wire import mavlink

__all__ = ["Ftp", "ftp_reply_payload"]

# MAVLink FTP (payload: seq u16, session u8, opcode u8, size u8, req_opcode u8,
# burst_complete u8, padding u8, offset u32, data[239])
_FTP_HEADER = struct.Struct("<HBBBBBBI")
_FTP_PAYLOAD_LEN = 251
_FTP_PATH_OPS = {mavlink.MAV_FTP_OPCODE_LISTDIRECTORY, mavlink.MAV_FTP_OPCODE_OPENFILERO,
                 mavlink.MAV_FTP_OPCODE_CREATEFILE, mavlink.MAV_FTP_OPCODE_REMOVEFILE,
                 mavlink.MAV_FTP_OPCODE_CREATEDIRECTORY, mavlink.MAV_FTP_OPCODE_REMOVEDIRECTORY,
                 mavlink.MAV_FTP_OPCODE_OPENFILEWO, mavlink.MAV_FTP_OPCODE_TRUNCATEFILE,
                 mavlink.MAV_FTP_OPCODE_RENAME, mavlink.MAV_FTP_OPCODE_CALCFILECRC}
_FTP_SESSION_OPS = {mavlink.MAV_FTP_OPCODE_TERMINATESESSION, mavlink.MAV_FTP_OPCODE_READFILE,
                    mavlink.MAV_FTP_OPCODE_WRITEFILE, mavlink.MAV_FTP_OPCODE_BURSTREADFILE}


def ftp_reply_payload(req: bytes) -> bytes | None:
    """The reply payload (251 bytes) to an FTP request payload; None when it is too short to
    be one."""
    if len(req) < _FTP_HEADER.size:
        return None
    seq, session, opcode, _size, _req_op, _burst, _pad, offset = _FTP_HEADER.unpack_from(req)
    if opcode == mavlink.MAV_FTP_OPCODE_RESETSESSION:
        reply_op, data = mavlink.MAV_FTP_OPCODE_ACK, b""
    else:
        if opcode in _FTP_PATH_OPS:
            err = mavlink.MAV_FTP_ERR_FILENOTFOUND
        elif opcode in _FTP_SESSION_OPS:
            err = mavlink.MAV_FTP_ERR_INVALIDSESSION
        else:
            err = mavlink.MAV_FTP_ERR_UNKNOWNCOMMAND
        reply_op, data = mavlink.MAV_FTP_OPCODE_NAK, bytes([err])
    payload = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, reply_op, len(data), opcode,
                               0, 0, offset) + data
    return payload + bytes(_FTP_PAYLOAD_LEN - len(payload))


class Ftp:
    """FILE_TRANSFER_PROTOCOL of one link (see the module doc)."""

    def __init__(self, link):
        self.link = link
        self.handlers = {"FILE_TRANSFER_PROTOCOL": self._on_ftp}

    def _on_ftp(self, m) -> None:
        payload = ftp_reply_payload(bytes(m.payload))
        if payload is None:
            self.link.stats["rx_rejected"] += 1
            return
        tx = self.link.transport.tx
        self.link.transport.send(tx.file_transfer_protocol_encode(
            0, m.get_srcSystem(), m.get_srcComponent(), list(payload)))
