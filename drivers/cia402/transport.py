"""How the CiA 402 state machine reaches its drive: one exchange per cycle (write the controlword,
the target and the mode; read the statusword, the actual current, the mode shown, the error
code), over CANopen (canopen + python-can: SDO on any python-can interface) or EtherCAT (pysoem:
PDOs in the process image). Transports block; the amplifier driver calls them from its own thread.
"""

from __future__ import annotations

import struct
from abc import ABC, abstractmethod
from dataclasses import dataclass

# object dictionary entries the profile uses (index, subindex, canopen data type code, access)
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
SUPPORTED_MODES = 0x6502
TARGET_TORQUE = 0x6071
RATED_CURRENT = 0x6075
CURRENT_ACTUAL = 0x6078
ERROR_CODE = 0x603F
ERROR_REGISTER = 0x1001

ERRORS = {0x2310: "over-current", 0x4210: "over-temperature (I²t)", 0x8130: "communication lost (life guard)",
          0x3210: "DC-link over-voltage", 0x3220: "DC-link under-voltage", 0x5530: "drive hardware"}


class TransportError(Exception):
    """The drive did not answer (or answered nonsense)."""


@dataclass(frozen=True, slots=True)
class DriveReading:
    statusword: int
    current_permille: int  # 0x6078, ‰ of the rated current
    mode_display: int
    error_code: int


class Cia402Transport(ABC):
    rated_current_a: float

    @abstractmethod
    def open(self) -> None:
        """Connect and read the drive's constants (rated current); raises TransportError."""

    @abstractmethod
    def exchange(self, controlword: int, target_permille: int, mode: int) -> DriveReading: ...

    @abstractmethod
    def close(self) -> None: ...


def object_dictionary():
    """The objects both sides agree on (the simulator serves them, the CANopen client reads them)."""
    import canopen
    from canopen.objectdictionary import ODVariable, datatypes

    od = canopen.ObjectDictionary()
    for index, name, kind, access, default in (
        (ERROR_REGISTER, "Error register", datatypes.UNSIGNED8, "ro", 0),
        (ERROR_CODE, "Error code", datatypes.UNSIGNED16, "ro", 0),
        (CONTROLWORD, "Controlword", datatypes.UNSIGNED16, "rw", 0),
        (STATUSWORD, "Statusword", datatypes.UNSIGNED16, "ro", 0),
        (MODES_OF_OPERATION, "Modes of operation", datatypes.INTEGER8, "rw", 0),
        (MODES_DISPLAY, "Modes of operation display", datatypes.INTEGER8, "ro", 0),
        (TARGET_TORQUE, "Target torque", datatypes.INTEGER16, "rw", 0),
        (RATED_CURRENT, "Motor rated current", datatypes.UNSIGNED32, "ro", 15000),
        (CURRENT_ACTUAL, "Current actual value", datatypes.INTEGER16, "ro", 0),
        (SUPPORTED_MODES, "Supported drive modes", datatypes.UNSIGNED32, "ro", (1 << 3) | (1 << 9)),
    ):
        variable = ODVariable(name, index, 0)
        variable.data_type = kind
        variable.access_type = access
        variable.default = default
        od.add_object(variable)
    return od


#: canopen's words for an answer that was another transfer's: of another kind, or for another object
LATE_REPLY = ("Unexpected response", "Node returned a value for")


def bus_options(interface: str, channel: str, bitrate: int | None = None, port: int | None = None) -> dict:
    """python-can's arguments for a bus: the drive's and its simulator's, from the same settings.
    ``port``: udp_multicast's UDP port (two rooms on one host need two: a socket bound to the port
    hears every group joined on the host)."""
    options: dict = {"interface": interface, "channel": channel}
    if bitrate:
        options["bitrate"] = bitrate
    if port is not None:
        options["port"] = port
    return options


class CANopenTransport(Cia402Transport):
    """SDO exchanges with a CiA 402 node on any python-can bus (virtual, socketcan, udp_multicast…)."""

    def __init__(self, interface: str, channel: str, node_id: int, bitrate: int | None = None,
                 timeout_s: float = 0.1, port: int | None = None) -> None:
        self.interface, self.channel, self.node_id, self.bitrate = interface, channel, node_id, bitrate
        self.port = port
        self.timeout_s = timeout_s
        self.rated_current_a = 0.0
        self.stale_replies = 0  # replies to an earlier transfer, read as this one's and tried again
        self._network = None
        self._node = None
        self._mode: int | None = None
        self._target: int | None = None
        self._mode_display = 0

    def open(self) -> None:
        import canopen

        network = canopen.Network()
        # The notifier thread only notices a disconnect between reads: canopen's 1 s cycle held
        # every shutdown for a second after the drive was already off.
        network.NOTIFIER_CYCLE = 0.05
        try:
            network.connect(**bus_options(self.interface, self.channel, self.bitrate, self.port))
            node = canopen.RemoteNode(self.node_id, object_dictionary())
            network.add_node(node)
            node.sdo.RESPONSE_TIMEOUT = self.timeout_s
            node.sdo.MAX_RETRIES = 1
            self._network, self._node = network, node
            self.rated_current_a = self._read(RATED_CURRENT) / 1000.0
        except TransportError:
            network.disconnect()
            raise
        except Exception as exc:  # python-can's and canopen's own errors
            network.disconnect()
            raise TransportError(f"CANopen {self.interface}:{self.channel} node {self.node_id}: {exc}") from exc
        if self.rated_current_a <= 0:
            raise TransportError(f"node {self.node_id} reports a rated current of {self.rated_current_a} A")

    def _transfer(self, what: str, index: int, transfer):
        """One SDO transfer, tried again once when the answer was another transfer's: a reply that
        came after its request had timed out (a busy host) sits in canopen's queue and is read as the
        answer to the next request (:data:`LATE_REPLY`). The transfers here are idempotent (a
        read, or a write of a value a cycle writes anyway), so the second try is safe, and a single
        late reply costs no cycle."""
        for attempt in (1, 2):
            try:
                return transfer()
            except Exception as exc:
                if attempt == 1 and any(words in str(exc) for words in LATE_REPLY):
                    self.stale_replies += 1
                    continue
                raise TransportError(f"node {self.node_id}: {what} 0x{index:04X}: {exc}") from exc
        raise AssertionError("unreachable")

    def _read(self, index: int) -> int:
        return int(self._transfer("reading", index, lambda: self._node.sdo[index].raw))  # type: ignore[union-attr]

    def _write(self, index: int, value: int) -> None:
        def write() -> None:
            self._node.sdo[index].raw = value  # type: ignore[union-attr]

        self._transfer("writing", index, write)

    def exchange(self, controlword: int, target_permille: int, mode: int) -> DriveReading:
        """Three SDO transfers a cycle in the steady state (controlword, statusword, current): the
        mode and the target go out only when they change, the mode shown is read back after a
        change, the error code only while the drive reports a fault (bit 3)."""
        if mode != self._mode:
            self._write(MODES_OF_OPERATION, mode)
            self._mode = mode
            self._mode_display = self._read(MODES_DISPLAY)
        if target_permille != self._target:
            self._write(TARGET_TORQUE, target_permille)
            self._target = target_permille
        self._write(CONTROLWORD, controlword)  # every cycle: the drive's life guard
        statusword = self._read(STATUSWORD)
        error = self._read(ERROR_CODE) if statusword & 0x0008 else 0
        return DriveReading(statusword, self._read(CURRENT_ACTUAL), self._mode_display, error)

    def close(self) -> None:
        if self._network is not None:
            self._network.disconnect()
        self._network = self._node = None
        self._mode = self._target = None


# ---- EtherCAT --------------------------------------------------------------------------------

RXPDO = struct.Struct("<Hhb")  # controlword 0x6040, target torque 0x6071, modes of operation 0x6060
TXPDO = struct.Struct("<HhbH")  # statusword 0x6041, current actual 0x6078, modes display 0x6061, error 0x603F


def pdo_entry(index: int, subindex: int, bits: int) -> int:
    return index << 16 | subindex << 8 | bits


RXPDO_MAP = [pdo_entry(CONTROLWORD, 0, 16), pdo_entry(TARGET_TORQUE, 0, 16), pdo_entry(MODES_OF_OPERATION, 0, 8)]
TXPDO_MAP = [pdo_entry(STATUSWORD, 0, 16), pdo_entry(CURRENT_ACTUAL, 0, 16), pdo_entry(MODES_DISPLAY, 0, 8),
             pdo_entry(ERROR_CODE, 0, 16)]


def map_pdos(slave) -> None:
    """Write the PDO assignment over CoE SDO while the slave is in PRE-OP (pysoem's config_func)."""
    for assign, pdo, entries in ((0x1C12, 0x1600, RXPDO_MAP), (0x1C13, 0x1A00, TXPDO_MAP)):
        slave.sdo_write(assign, 0, struct.pack("<B", 0))
        slave.sdo_write(pdo, 0, struct.pack("<B", 0))
        for k, entry in enumerate(entries, start=1):
            slave.sdo_write(pdo, k, struct.pack("<I", entry))
        slave.sdo_write(pdo, 0, struct.pack("<B", len(entries)))
        slave.sdo_write(assign, 1, struct.pack("<H", pdo))
        slave.sdo_write(assign, 0, struct.pack("<B", 1))


class EtherCATTransport(Cia402Transport):
    """The drive as slave ``position`` of a pysoem master on ``ifname`` (needs CAP_NET_RAW). One
    exchange is one process-data cycle, so the driver's thread is the cyclic task."""

    SAFEOP, OP = 4, 8

    def __init__(self, ifname: str, position: int = 0, master=None) -> None:
        self.ifname, self.position = ifname, position
        self._master = master  # tests pass a fake; otherwise pysoem.Master()
        self.rated_current_a = 0.0

    def open(self) -> None:
        if self._master is None:
            try:
                import pysoem
            except ImportError as exc:
                raise TransportError("EtherCAT needs pysoem (pip install pysoem)") from exc
            self._master = pysoem.Master()
        m = self._master
        try:
            m.open(self.ifname)
            if m.config_init() <= self.position:
                raise TransportError(f"no EtherCAT slave at position {self.position} on {self.ifname}")
            slave = m.slaves[self.position]
            slave.config_func = map_pdos
            m.config_map()
            if m.state_check(self.SAFEOP, 50_000) != self.SAFEOP:
                raise TransportError(f"EtherCAT slave {self.position} did not reach SAFE-OP")
            self.rated_current_a = struct.unpack("<I", slave.sdo_read(RATED_CURRENT, 0))[0] / 1000.0
            m.state = self.OP
            m.send_processdata()
            m.receive_processdata(2000)
            m.write_state()
            if m.state_check(self.OP, 50_000) != self.OP:
                raise TransportError(f"EtherCAT slave {self.position} did not reach OP")
        except TransportError:
            raise
        except Exception as exc:
            raise TransportError(f"EtherCAT on {self.ifname}: {exc}") from exc

    def exchange(self, controlword: int, target_permille: int, mode: int) -> DriveReading:
        m = self._master
        slave = m.slaves[self.position]
        slave.output = RXPDO.pack(controlword, target_permille, mode)
        m.send_processdata()
        wkc = m.receive_processdata(2000)
        if wkc < m.expected_wkc:
            raise TransportError(f"EtherCAT working counter {wkc}, expected {m.expected_wkc}")
        return DriveReading(*TXPDO.unpack(bytes(slave.input)[:TXPDO.size]))

    def close(self) -> None:
        if self._master is not None:
            try:
                self._master.state = 1  # INIT
                self._master.write_state()
                self._master.close()
            except Exception:
                pass
