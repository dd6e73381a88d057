"""An independent oracle of the wire formats for tests: the CRC-16 and the sensor sub's
frame written from the documents (docs/sensor-sub-protocol.md, docs/turntable-modbus.md),
bit by bit, sharing no code with the drivers or the simulator, so a fault in their table
CRC or framing cannot hide behind a copy of itself."""

from __future__ import annotations

import struct

SENSOR_SYNC = b"\xa5\x5a"


def crc16(data: bytes) -> int:
    """CRC-16/MODBUS (reflected polynomial 0xA001, initial 0xFFFF), bit by bit; it goes on
    the line low byte first (the sensor sub's frames and Modbus RTU alike)."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc


def crc16_bytes(data: bytes) -> bytes:
    """The CRC as it goes on the line: two bytes, low first."""
    return crc16(data).to_bytes(2, "little")


def sensor_frame(frame_type: int, payload: bytes) -> bytes:
    """A sensor-sub frame: sync, type, length, payload, CRC of everything before it."""
    body = SENSOR_SYNC + bytes((frame_type, len(payload))) + payload
    return body + struct.pack("<H", crc16(body))


def rtu_frame(pdu: bytes, unit: int = 1) -> bytes:
    """A Modbus RTU frame: unit, PDU, CRC."""
    adu = bytes([unit]) + pdu
    return adu + crc16_bytes(adu)
