"""Loading a calibration block into the sensor sub and reading it back (protocol version 2).

The sequence ``docs/sensor-sub-protocol.md`` prescribes ("Loading a block"): every chunk
written and its CRC-32 as stored compared with the host's (a chunk that came back different
is written again), the commit (the sub checks the staged block before it activates it), then
the whole active block read back and compared with the one written, bit for bit or, from a
sub that stores binary32, within binary32 rounding.  A block is loaded only when all of that
held; every failure raises with the reason, and the sub's own checks mean a failed load
leaves the previous block active.
"""

from __future__ import annotations

from dataclasses import dataclass

from bench.ports import FAULT, ToolBlock
from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf
from drivers.sensor_sub import SensorCommandError, SensorError, SensorSub

CHUNK_RETRIES = 2  # writes of a chunk after the first whose stored CRC differed


class CalLoadError(SensorError):
    """The block could not be loaded, or what the sub holds is not what was written."""

    kind = FAULT


@dataclass(frozen=True)
class ActiveBlock:
    """What READ_CAL says the sub holds: its state and, when valid, the block and its CRC."""

    state: sf.CalState
    block: cb.CalBlock | None = None
    crc32: int = 0
    problem: str = ""  # why a block the sub calls valid did not decode (a read error)


@dataclass(frozen=True)
class LoadOutcome:
    written_crc: int  # the CRC-32 of the block written
    active_crc: int  # the CRC-32 of the block the sub made active (≠ written: binary32)
    read_back: cb.CalBlock
    rewrites: int  # chunks written again because their stored CRC differed

    @property
    def binary32(self) -> bool:
        return self.read_back.binary32


def read_active(sub: SensorSub) -> ActiveBlock:
    """The sub's active block, read in chunks and decoded."""
    head = sub.read_cal(0, 0)
    state = sf.CalState(head.state) if head.state in tuple(sf.CalState) else sf.CalState.INVALID
    if state != sf.CalState.VALID:
        return ActiveBlock(state)
    raw = b"".join(sub.read_cal(at, min(sf.CAL_CHUNK, head.length - at)).data
                   for at in range(0, head.length, sf.CAL_CHUNK))
    try:
        block = cb.decode(raw)
    except cb.CalBlockError as exc:
        return ActiveBlock(sf.CalState.INVALID, problem=f"read back: {exc}")
    return ActiveBlock(state, block, cb.block_crc(raw))


def load(sub: SensorSub, block: cb.CalBlock) -> LoadOutcome:
    """Write, commit, read back and compare; raises ``CalLoadError`` (or the sub's refusal,
    ``SensorCommandError``: CAL_STAGE when it lost the staging area) if it was not loaded."""
    raw = block.encode()
    rewrites = 0
    for offset, data in cb.chunks(raw):
        for _ in range(CHUNK_RETRIES + 1):
            reply = sub.write_cal(offset, data)
            if (reply.offset, reply.count, reply.crc32) == (offset, len(data), cb.crc32(data)):
                break
            rewrites += 1
        else:
            raise CalLoadError(f"the chunk at offset {offset} came back different "
                               f"{CHUNK_RETRIES + 1} times (CRC-32 {reply.crc32:08X}, "
                               f"written {cb.crc32(data):08X}); nothing was committed")
    written_crc = cb.block_crc(raw)
    try:
        committed = sub.commit_cal(len(raw), written_crc)
    except SensorCommandError as exc:
        if exc.code != sf.ErrorCode.CAL_STAGE:
            raise
        was = read_active(sub)
        still = f"block {was.crc32:08X}" if was.block else was.state.name.lower()
        raise CalLoadError(f"the sub lost the staged block before the commit (a power loss "
                           f"or reset during the load): nothing was loaded, its active "
                           f"calibration is still {still}; load again") from exc
    active = read_active(sub)
    if active.problem:  # the sub calls its block valid, but what it sends back is not it
        raise CalLoadError(f"read-back mismatch: the block read back from the sub is not "
                           f"the one committed ({written_crc:08X}): "
                           f"{active.problem.removeprefix('read back: ')}; the sub's memory "
                           f"does not hold what was written, its block is unusable")
    if active.block is None:
        raise CalLoadError(f"after the commit the sub reports its block "
                           f"{active.state.name.lower()}")
    if active.crc32 != committed.crc32 or not block.matches(active.block):
        raise CalLoadError(f"read-back mismatch: the sub holds block {active.crc32:08X} "
                           f"(committed {committed.crc32:08X}), not the one written "
                           f"({written_crc:08X})")
    return LoadOutcome(written_crc, active.crc32, active.block, rewrites)


class SubMemory:
    """The sub's calibration memory behind the core's ``ToolMemory`` port: what a
    verification of the tool's own output needs (its active block, its output mode)."""

    corrected_flag = sf.CORRECTED

    def __init__(self, sub: SensorSub) -> None:
        self.sub = sub

    def active_block(self) -> ToolBlock:
        ident = self.sub.identify()
        if ident.protocol < sf.CAL_PROTOCOL_VERSION:
            return ToolBlock("unsupported", problem=f"sub {ident.serial} speaks protocol "
                             f"{ident.protocol}: it holds no calibration")
        active = read_active(self.sub)
        blk = active.block
        if blk is None:
            return ToolBlock(active.state.name.lower(), problem=active.problem)
        return ToolBlock("valid", blk.run_uid, blk.certificate, active.crc32, tuple(blk.K),
                         tuple(blk.b), blk.binary32, blk.thermal)

    def set_corrected(self, corrected: bool) -> None:
        self.sub.set_output(corrected)
