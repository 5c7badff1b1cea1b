"""The CiA 402 state machine against the profile's tables, and the EtherCAT PDO layout against a
fake pysoem master (no EtherCAT slave can be simulated on loopback)."""

from __future__ import annotations

import struct

import pytest

from drivers.cia402 import statemachine as sm
from drivers.cia402.transport import RXPDO_MAP, TXPDO_MAP, EtherCATTransport, TransportError, map_pdos


@pytest.mark.parametrize(("statusword", "state"), [
    (0x0000, sm.State.NOT_READY_TO_SWITCH_ON), (0x0250, sm.State.SWITCH_ON_DISABLED),
    (0x0231, sm.State.READY_TO_SWITCH_ON), (0x0233, sm.State.SWITCHED_ON), (0x0237, sm.State.OPERATION_ENABLED),
    (0x0217, sm.State.QUICK_STOP_ACTIVE), (0x021F, sm.State.FAULT_REACTION_ACTIVE), (0x0218, sm.State.FAULT),
])
def test_statusword_decoding_ignores_the_bits_outside_the_mask(statusword: int, state: sm.State) -> None:
    assert sm.state_of(statusword) == state
    assert sm.state_of(sm.STATUSWORD[state]) == state  # what the simulated drive reports decodes back


@pytest.mark.parametrize("start", list(sm.State))
def test_every_state_reaches_operation_enabled_by_the_controlwords(start: sm.State) -> None:
    state, controlword = start, 0
    if state == sm.State.NOT_READY_TO_SWITCH_ON:
        state = sm.State.SWITCH_ON_DISABLED  # transition 1 is the drive's own
    if state == sm.State.FAULT_REACTION_ACTIVE:
        state = sm.State.FAULT  # transition 14 is the drive's own
    for _ in range(8):
        previous, controlword = controlword, sm.controlword_towards(state, sm.State.OPERATION_ENABLED, controlword)
        state = sm.drive_transition(state, controlword, previous)
        if state == sm.State.OPERATION_ENABLED:
            break
    assert state == sm.State.OPERATION_ENABLED


def test_fault_reset_acts_on_the_rising_edge_only() -> None:
    assert sm.drive_transition(sm.State.FAULT, sm.FAULT_RESET, 0) == sm.State.SWITCH_ON_DISABLED
    assert sm.drive_transition(sm.State.FAULT, sm.FAULT_RESET, sm.FAULT_RESET) == sm.State.FAULT  # held high
    assert sm.controlword_towards(sm.State.FAULT, sm.State.OPERATION_ENABLED, sm.FAULT_RESET) == 0  # release first


def test_quick_stop_and_disable_voltage() -> None:
    assert sm.drive_transition(sm.State.OPERATION_ENABLED, sm.QUICK_STOP, sm.ENABLE_OPERATION) == \
        sm.State.QUICK_STOP_ACTIVE
    assert sm.drive_transition(sm.State.OPERATION_ENABLED, sm.DISABLE_VOLTAGE, 0) == sm.State.SWITCH_ON_DISABLED
    assert sm.drive_transition(sm.State.OPERATION_ENABLED, sm.DISABLE_OPERATION, 0) == sm.State.SWITCHED_ON
    assert sm.controlword_towards(sm.State.OPERATION_ENABLED, sm.State.SWITCH_ON_DISABLED) == sm.DISABLE_VOLTAGE


class FakeSlave:
    def __init__(self) -> None:
        self.sdo: list[tuple[int, int, bytes]] = []
        self.output = b""
        self.input = struct.pack("<HhbH", 0x0237, 200, 10, 0)
        self.config_func = None

    def sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        self.sdo.append((index, subindex, data))

    def sdo_read(self, index: int, subindex: int) -> bytes:
        assert (index, subindex) == (0x6075, 0)
        return struct.pack("<I", 15000)  # 15 A rated


class FakeMaster:
    def __init__(self, wkc: int = 3) -> None:
        self.slaves = [FakeSlave()]
        self.expected_wkc = 3
        self.wkc = wkc
        self.state = 0
        self.sent: list[bytes] = []

    def open(self, ifname: str) -> None:
        self.ifname = ifname

    def config_init(self) -> int:
        return 1

    def config_map(self) -> None:
        self.slaves[0].config_func(self.slaves[0])

    def state_check(self, state: int, timeout_us: int) -> int:
        return state

    def send_processdata(self) -> None:
        self.sent.append(self.slaves[0].output)

    def receive_processdata(self, timeout_us: int) -> int:
        return self.wkc

    def write_state(self) -> None:
        pass

    def close(self) -> None:
        pass


def test_ethercat_pdo_mapping_and_packing() -> None:
    master = FakeMaster()
    transport = EtherCATTransport("eth0", master=master)
    transport.open()
    slave = master.slaves[0]
    # the RxPDO assignment 0x1C12 → 0x1600: controlword, target torque, mode; TxPDO 0x1C13 → 0x1A00
    entries = [struct.unpack("<I", data)[0] for index, sub, data in slave.sdo if index == 0x1600 and sub > 0]
    assert entries == RXPDO_MAP == [0x60400010, 0x60710010, 0x60600008]
    assert [struct.unpack("<I", d)[0] for i, s, d in slave.sdo if i == 0x1A00 and s > 0] == TXPDO_MAP
    assert (0x1C12, 1, struct.pack("<H", 0x1600)) in slave.sdo and (0x1C13, 1, struct.pack("<H", 0x1A00)) in slave.sdo
    assert transport.rated_current_a == 15.0
    reading = transport.exchange(0x000F, -400, 10)
    assert master.sent[-1] == struct.pack("<Hhb", 0x000F, -400, 10) == b"\x0f\x00\x70\xfe\x0a"
    assert (reading.statusword, reading.current_permille, reading.mode_display, reading.error_code) == \
        (0x0237, 200, 10, 0)


def test_ethercat_working_counter_short_is_an_error() -> None:
    master = FakeMaster(wkc=1)
    transport = EtherCATTransport("eth0", master=master)
    transport.open()
    with pytest.raises(TransportError, match="working counter 1, expected 3"):
        transport.exchange(0x000F, 0, 10)


def test_map_pdos_order_disables_the_assignment_while_it_is_changed() -> None:
    slave = FakeSlave()
    map_pdos(slave)
    first = slave.sdo[0]
    assert first == (0x1C12, 0, b"\x00")  # assignment off before the PDO's entries change
    assert slave.sdo[-1] == (0x1C13, 0, b"\x01")


class FlakyMaster(FakeMaster):
    """A master whose next ``fail_next`` exchanges come back with a short working counter."""

    def __init__(self) -> None:
        super().__init__()
        self.fail_next = 0
        self.failed_sends: list[int] = []  # indices into ``sent`` of the frames whose exchange failed

    def receive_processdata(self, timeout_us: int) -> int:
        if self.fail_next > 0:
            self.fail_next -= 1
            self.failed_sends.append(len(self.sent) - 1)
            return 1
        return self.wkc


async def test_a_missed_exchange_is_retried_with_the_setpoint_held_and_a_run_of_them_is_a_lost_drive() -> None:
    import asyncio

    from drivers.base import LinkState
    from drivers.cia402.driver import LOST_AFTER_S, Cia402AmplifierDriver
    from drivers.config import Cia402AmplifierDriverConfig

    master = FlakyMaster()
    config = Cia402AmplifierDriverConfig(kind="cia402", transport="ethercat", slew_a_s=5.0)  # 50 mA a cycle
    driver = Cia402AmplifierDriver(config, transport=EtherCATTransport("eth0", master=master))

    async def until(predicate) -> None:
        for _ in range(300):
            if predicate():
                return
            await asyncio.sleep(0.01)
        raise AssertionError("condition not met in time")

    await driver.connect()
    try:
        driver.set_current(5.0)  # a 1 s ramp
        await until(lambda: driver._setpoint_a > 0.5)
        master.fail_next = 1
        await until(lambda: master.failed_sends and len(master.sent) > master.failed_sends[-1] + 3)
        assert driver.link.state == LinkState.CONNECTED and driver.link.missed == 1
        assert driver.status().target_current_a == 5.0 and driver.status().fault is None
        # the cycle after a failed one sends the same setpoint again: the drive never got the step
        i = master.failed_sends[-1]
        torque = [struct.unpack("<Hhb", s)[1] if len(s) == 5 else None for s in master.sent]
        assert 0 < torque[i] < 333 and torque[i + 1] == torque[i] and torque[i + 2] > torque[i], torque[i - 2:i + 4]
        master.fail_next = round(3 * LOST_AFTER_S * config.cycle_hz)
        await until(lambda: driver.link.state == LinkState.LOST)
        assert driver.status().target_current_a == 0.0 and "not answering" in driver.status().fault
    finally:
        await driver.close()
