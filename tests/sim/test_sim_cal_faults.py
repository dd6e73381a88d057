"""The simulated sub's calibration faults as scenario keys (``[faults] cal_*``) and the worn
memory cell: what is read back is not what was committed, and the sub says invalid after a
power-up.  The faults through ``magbench tool load``: tests/app/test_tool_load.py."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers import sensor_calblock as cb
from drivers import sensor_frames as sf
from sim_drivers.scenario import CalFaults, scenario_from_dict
from sim_drivers.sensor_calmemory import WORN_BIT, CalMemory

BLOCK = cb.CalBlock(K=(1.02, 0.01, -0.005, 0.0, 0.98, 0.002, 0.004, -0.003, 1.01),
                    b=(12.5, -20.25, 6.0), serial="SIM-000000", run_uid="R-20261222-0001")


def test_the_cal_fault_keys_parse() -> None:
    assert scenario_from_dict({}).cal_faults == CalFaults()
    sc = scenario_from_dict({"faults": {"cal_power_loss_after_chunks": 2,
                                        "cal_corrupt_chunk": True, "cal_worn_cell": 60}})
    assert sc.cal_faults == CalFaults(2, False, True, 60)
    assert scenario_from_dict({"faults": {"cal_power_loss_before_commit": True}}
                              ).cal_faults.power_loss_before_commit


@pytest.mark.parametrize(("faults", "words"), [
    ({"cal_power_loss_after_chunks": 0}, "cal_power_loss_after_chunks must be a whole number"),
    ({"cal_power_loss_after_chunks": True}, "cal_power_loss_after_chunks must be a whole"),
    ({"cal_worn_cell": cb.BLOCK_LEN}, f"cal_worn_cell must be a byte of the block, 0 to "
                                      f"{cb.BLOCK_LEN - 1}"),
    ({"cal_corrupt_chunk": 1}, "cal_corrupt_chunk must be true or false"),
    ({"cal_power_loss_after_chunks": 1, "cal_power_loss_before_commit": True},
     "the power is lost once"),
    ({"cal_power_lost": 1}, "cal_power_lost"),
])
def test_a_bad_cal_fault_is_one_error_naming_the_key(faults: dict, words: str) -> None:
    with pytest.raises(ValueError) as err:
        scenario_from_dict({"faults": faults})
    assert words in str(err.value)


def write_block(memory: CalMemory) -> tuple[int, int]:
    raw = BLOCK.encode()
    for offset, data in cb.chunks(raw):
        memory.write(offset, len(data), data)
    return memory.commit(len(raw), cb.block_crc(raw))


@pytest.mark.parametrize("folder", [False, True])
def test_a_worn_cell_reads_back_other_than_committed_then_invalid(tmp_path: Path,
                                                                  folder: bool) -> None:
    memory = CalMemory("SIM-000000", tmp_path if folder else None, worn_cell=60)
    length, crc = write_block(memory)
    assert (length, crc) == (cb.BLOCK_LEN, cb.block_crc(BLOCK.encode()))  # as it checked
    state, _, head = memory.read(0, 56)
    _, _, rest = memory.read(56, 56)
    assert state == sf.CalState.VALID  # the firmware does not know yet
    sent = head + rest
    assert sent[60] == BLOCK.encode()[60] ^ WORN_BIT and sent[:60] == BLOCK.encode()[:60]
    whole = b"".join(memory.read(at, min(56, cb.BLOCK_LEN - at))[2]
                     for at in range(0, cb.BLOCK_LEN, 56))
    with pytest.raises(cb.CalBlockError, match="CRC-32"):
        cb.decode(whole)
    memory.power_up()
    assert memory.state == sf.CalState.INVALID


def test_without_a_worn_cell_the_block_reads_back_as_committed(tmp_path: Path) -> None:
    memory = CalMemory("SIM-000000", tmp_path)
    write_block(memory)
    memory.power_up()
    assert memory.state == sf.CalState.VALID and memory.stored == BLOCK.encode()
