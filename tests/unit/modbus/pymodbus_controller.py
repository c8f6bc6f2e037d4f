#!/usr/bin/python3
"""An outside Modbus peer for the polarig Modbus back ends: a pymodbus 3.0
server (TCP, or RTU on a serial port/pty when pyserial is present) serving the
default register map of docs/backends/modbus.md, written from that document,
not from the C++ code. Every write it accepts is logged as one JSON line, so
the test can check what actually arrived on the wire.

Usage: pymodbus_controller.py --log FILE --leds N (--tcp PORT | --rtu TTY)
       [--unit 1] [--lifetime 30]
Exits by itself after --lifetime seconds, so a crashed test leaves nothing behind.
"""
import argparse
import json
import os
import sys
import threading
import time

try:
    from pymodbus.datastore import ModbusSequentialDataBlock, ModbusSlaveContext, ModbusServerContext
    from pymodbus.server import StartTcpServer
except ImportError as e:  # the test turns this into a skip
    print("pymodbus unavailable: %s" % e, file=sys.stderr)
    sys.exit(77)

# The default map (docs/backends/modbus.md), wire addresses.
STATUS, FAULT, MAP_VERSION, LED_COUNT, TABLE_CAPACITY, STROBE, PULSE_COUNT = 0, 1, 2, 3, 4, 5, 6
POL_TARGET, POL_IN_POSITION, PATTERN_SELECT, LIVE_PATTERN, TABLE_ENTRIES = 7, 8, 9, 10, 11
PATTERN_APPLY, ADVANCE_DELAY, DIRECT_BASE, TABLE_BASE = 12, 13, 256, 4096
CAPACITY = 64
SWITCH_S = 0.02


class Controller(ModbusSequentialDataBlock):
    def __init__(self, leds, log):
        super().__init__(0, [0] * (TABLE_BASE + CAPACITY * leds))
        self.leds = leds
        self.log = log
        self.lock = threading.Lock()
        self.moved_at = 0.0
        self.sequencing = False
        self.showing = 0
        self.pulses = 0
        self.live = 0xFFFF
        super().setValues(MAP_VERSION, [1])
        super().setValues(LED_COUNT, [leds])
        super().setValues(TABLE_CAPACITY, [CAPACITY])

    def event(self, **kw):
        self.log.write(json.dumps(kw) + "\n")
        self.log.flush()

    def getValues(self, address, count=1):
        with self.lock:
            in_pos = 1 if time.monotonic() - self.moved_at >= SWITCH_S else 0
            status = 1 | (4 if self.sequencing else 0) | (8 if in_pos else 0)
            super().setValues(STATUS, [status])
            super().setValues(POL_IN_POSITION, [in_pos])
            super().setValues(PULSE_COUNT, [self.pulses & 0xFFFF])
            super().setValues(LIVE_PATTERN, [self.live])
            return super().getValues(address, count)

    def setValues(self, address, values):
        with self.lock:
            super().setValues(address, values)
            for i, v in enumerate(values):
                a = address + i
                if a == PATTERN_APPLY and v:
                    self.sequencing = False
                    self.event(op="apply", values=super().getValues(DIRECT_BASE, self.leds))
                elif a == POL_TARGET:
                    self.moved_at = time.monotonic()
                    self.event(op="move", target=v)
                elif a == PATTERN_SELECT:
                    self.sequencing = True
                    self.showing = v
                    self.live = 0xFFFF
                    self.event(op="select", entry=v)
                elif a == STROBE and v:
                    self.pulses += 1
                    if self.sequencing:
                        # No advance delay here: latch, then show the next entry.
                        self.live = self.showing
                        n = super().getValues(TABLE_ENTRIES, 1)[0] or 1
                        self.showing = (self.showing + 1) % n
                    self.event(op="strobe", live=self.live)
                elif a == TABLE_ENTRIES:
                    base = super()
                    entries = [base.getValues(TABLE_BASE + e * self.leds, self.leds) for e in range(v)]
                    self.event(op="table", entries=entries)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--log", required=True)
    ap.add_argument("--leds", type=int, required=True)
    ap.add_argument("--tcp", type=int)
    ap.add_argument("--rtu")
    ap.add_argument("--unit", type=int, default=1)
    ap.add_argument("--lifetime", type=float, default=30.0)
    a = ap.parse_args()
    log = open(a.log, "a")
    block = Controller(a.leds, log)
    slave = ModbusSlaveContext(hr=block, zero_mode=True)
    context = ModbusServerContext(slaves={a.unit: slave}, single=False)
    threading.Timer(a.lifetime, lambda: os._exit(3)).start()
    if a.tcp:
        StartTcpServer(context=context, address=("127.0.0.1", a.tcp), allow_reuse_address=True)
    else:
        try:
            from pymodbus.server import StartSerialServer
            from pymodbus.transaction import ModbusRtuFramer
            import serial  # noqa: F401  (pymodbus needs pyserial for RTU)
        except ImportError as e:
            print("pymodbus RTU unavailable: %s" % e, file=sys.stderr)
            sys.exit(77)
        StartSerialServer(context=context, framer=ModbusRtuFramer, port=a.rtu, baudrate=115200)


if __name__ == "__main__":
    main()
