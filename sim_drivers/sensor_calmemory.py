"""The simulated sub's calibration memory, as its firmware keeps it (protocol version 2).

A staging area in RAM that WRITE_CAL fills chunk by chunk (with a mask of the bytes written
since the last commit or power-up), the active block in non-volatile memory, and the checks
COMMIT_CAL makes before the staged block replaces the active one: every byte written, the
length, the CRC-32 (the block's own and the host's), the layout, the serial.  A failed
command changes nothing.  The non-volatile memory is a file per serial in ``state_dir``
(written atomically, so a power loss during the write leaves the old block), or, without a
folder, this object itself.  With ``binary32`` the values are rounded to binary32 when they
are stored, as many tools' EEPROM does.  ``worn_cell`` is a byte of the non-volatile copy
one of whose bits no longer holds what is programmed (it reads back inverted): a block
committed over it reads back different from what was committed, and fails its CRC at the
next power-up.

``apply`` is the firmware's correction: B = K diag(1 + k_T ΔT)(m − b − b_T ΔT) in binary64
on the stored values.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf

WORN_BIT = 0x04  # the bit of ``worn_cell`` that reads back inverted


class CalCommandError(Exception):
    """A calibration command the firmware refuses: the ERROR code it answers with."""

    def __init__(self, code: sf.ErrorCode) -> None:
        super().__init__(code.name)
        self.code = code


class CalMemory:
    """One sub's calibration memory (staging area, active block, non-volatile copy)."""

    def __init__(self, serial: str, state_dir: Path | None = None, *,
                 binary32: bool = False, worn_cell: int | None = None) -> None:
        self.serial, self.state_dir, self.binary32 = serial, state_dir, binary32
        self.worn_cell = worn_cell
        self._nvm: bytes | None = None  # the non-volatile copy when there is no folder
        self.corrupt_next_chunk = False  # fault: the next chunk is stored with a bit flipped
        self.power_up()

    # --- power -------------------------------------------------------------------------

    def power_up(self) -> None:
        """RAM is lost, the active block is read back from non-volatile memory and checked."""
        self._staging = bytearray(cb.BLOCK_LEN)
        self._written = np.zeros(cb.BLOCK_LEN, bool)
        self._given_crc = -1  # the CRC the last commit was given (a repeat is answered)
        self.stored = self._read_nvm()
        try:
            self.block: cb.CalBlock | None = None if self.stored is None \
                else cb.decode(self.stored)
        except cb.CalBlockError:
            self.block = None

    @property
    def state(self) -> sf.CalState:
        if self.stored is None:
            return sf.CalState.NONE
        return sf.CalState.VALID if self.block is not None else sf.CalState.INVALID

    @property
    def active_crc(self) -> int:
        # the block the firmware checked and corrects with (RAM), whatever the memory gives
        return cb.block_crc(self.block.encode()) if self.block is not None else 0

    @property
    def _path(self) -> Path | None:
        return None if self.state_dir is None else self.state_dir / f"{self.serial}.calblock"

    def _read_nvm(self) -> bytes | None:
        path = self._path
        if path is None:
            stored = self._nvm
        else:
            try:
                stored = path.read_bytes()
            except FileNotFoundError:
                return None
        if stored is None or self.worn_cell is None or self.worn_cell >= len(stored):
            return stored
        worn = bytearray(stored)
        worn[self.worn_cell] ^= WORN_BIT
        return bytes(worn)

    def _write_nvm(self, block: bytes) -> None:
        path = self._path
        if path is None:
            self._nvm = block
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_bytes(block)
        os.replace(tmp, path)

    def corrupt_stored(self, byte: int = 100) -> None:
        """Fault: one bit of the non-volatile copy flips (seen at the next power-up)."""
        stored = self._read_nvm()
        if stored is None:
            raise RuntimeError("no block stored to corrupt")
        bad = bytearray(stored)
        bad[byte] ^= 0x04
        self._write_nvm(bytes(bad))

    # --- commands ----------------------------------------------------------------------

    def write(self, offset: int, count: int, data: bytes) -> int:
        """WRITE_CAL; returns the CRC-32 of the chunk as stored."""
        if not 1 <= count <= sf.CAL_CHUNK or offset + count > cb.BLOCK_LEN:
            raise CalCommandError(sf.ErrorCode.CAL_RANGE)
        chunk = bytearray(data[:count])
        if self.corrupt_next_chunk:
            self.corrupt_next_chunk = False
            chunk[count // 2] ^= 0x01
        self._staging[offset:offset + count] = chunk
        self._written[offset:offset + count] = True
        return cb.crc32(chunk)

    def commit(self, length: int, crc: int) -> tuple[int, int]:
        """COMMIT_CAL; returns the active block's (length, CRC-32)."""
        if not self._written.any() and self.block is not None and self.stored is not None \
                and length == len(self.stored) and crc in (self.active_crc, self._given_crc):
            return len(self.stored), self.active_crc  # a repeat: its reply was lost
        if not 0 < length <= cb.BLOCK_LEN or not self._written[:length].all():
            raise CalCommandError(sf.ErrorCode.CAL_STAGE)
        staged = bytes(self._staging[:length])
        if length != cb.BLOCK_LEN:
            raise CalCommandError(sf.ErrorCode.CAL_INVALID)
        if cb.crc32(staged[:-4]) != cb.block_crc(staged) or cb.block_crc(staged) != crc:
            raise CalCommandError(sf.ErrorCode.CAL_CRC)
        try:
            block = cb.decode(staged)
        except cb.CalBlockError:
            raise CalCommandError(sf.ErrorCode.CAL_INVALID) from None
        if block.serial != self.serial:
            raise CalCommandError(sf.ErrorCode.CAL_SERIAL)
        if self.binary32:
            block = block.as_binary32()
        self._write_nvm(block.encode())
        # what READ_CAL sends is what the memory gives back (a worn cell: not what was
        # written); the firmware corrects with the block it just checked, in RAM
        self.stored, self.block, self._given_crc = self._read_nvm(), block, crc
        self._staging[:] = bytes(cb.BLOCK_LEN)
        self._written[:] = False
        return cb.BLOCK_LEN, self.active_crc

    def read(self, offset: int, count: int) -> tuple[sf.CalState, int, bytes]:
        """READ_CAL: (state, the active block's length, the bytes asked for)."""
        if count > sf.CAL_CHUNK:
            raise CalCommandError(sf.ErrorCode.CAL_RANGE)
        state = self.state
        if state != sf.CalState.VALID or self.stored is None:
            return state, 0, b""
        if offset + count > len(self.stored):
            raise CalCommandError(sf.ErrorCode.CAL_RANGE)
        return state, len(self.stored), self.stored[offset:offset + count]

    # --- the correction ----------------------------------------------------------------

    def apply(self, m_uT: np.ndarray, temp_c: np.ndarray) -> np.ndarray:
        """B (N×3, µT) from the raw readings as the frames carry them, with the active block."""
        block = self.block
        if block is None:
            raise CalCommandError(sf.ErrorCode.NO_CAL)
        K = np.asarray(block.K, float).reshape(3, 3)
        d = np.asarray(m_uT, float) - np.asarray(block.b, float)
        if block.thermal:
            dT = (np.asarray(temp_c, float) - float(block.t_ref_c or 0.0))[:, None]
            d = (d - np.asarray(block.db_dT_uT_per_c) * dT) * \
                (1.0 + np.asarray(block.dk_dT_per_c) * dT)
        return d @ K.T
