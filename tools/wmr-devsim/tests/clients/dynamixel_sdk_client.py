"""ROBOTIS's own DYNAMIXEL SDK (PyPI `dynamixel-sdk`) against the emulated servos of
`wmr-devsim dynamixel`: the vendor's client, written from the same manual, must find the
servos and drive them as it drives real ones. Prints one JSON object of what it saw; exits 1
on any communication failure (with the SDK's own words), 2 when the SDK is not installed.

Usage: python3 dynamixel_sdk_client.py PORT RIGHT_ID LEFT_ID
"""

import json
import sys
import time

try:
    from dynamixel_sdk import (
        COMM_SUCCESS,
        GroupSyncRead,
        GroupSyncWrite,
        PacketHandler,
        PortHandler,
    )
except ImportError:
    print("dynamixel_sdk is not installed: pip install dynamixel-sdk", file=sys.stderr)
    sys.exit(2)

OPERATING_MODE = 11
PWM_LIMIT = 36
TORQUE_ENABLE = 64
GOAL_PWM = 100
PRESENT_VELOCITY = 128
PRESENT_POSITION = 132
PRESENT_INPUT_VOLTAGE = 144


def check(what, result, error, packet):
    if result != COMM_SUCCESS:
        print(f"{what}: {packet.getTxRxResult(result)}", file=sys.stderr)
        sys.exit(1)
    if error != 0:
        print(f"{what}: {packet.getRxPacketError(error)}", file=sys.stderr)
        sys.exit(1)


def main():
    port_name, right, left = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    port = PortHandler(port_name)
    packet = PacketHandler(2.0)
    if not port.openPort() or not port.setBaudRate(57600):
        print(f"cannot open {port_name}", file=sys.stderr)
        sys.exit(1)
    seen = {}
    for dxl_id in (right, left):
        model, result, error = packet.ping(port, dxl_id)
        check(f"ping {dxl_id}", result, error, packet)
        seen[f"model_{dxl_id}"] = model
        limit, result, error = packet.read2ByteTxRx(port, dxl_id, PWM_LIMIT)
        check(f"read PWM Limit of {dxl_id}", result, error, packet)
        seen[f"pwm_limit_{dxl_id}"] = limit
        result, error = packet.write1ByteTxRx(port, dxl_id, TORQUE_ENABLE, 0)
        check(f"torque off {dxl_id}", result, error, packet)
        result, error = packet.write1ByteTxRx(port, dxl_id, OPERATING_MODE, 16)
        check(f"PWM mode {dxl_id}", result, error, packet)
        # The manual: the mode change reset Goal PWM to PWM Limit.
        goal, result, error = packet.read2ByteTxRx(port, dxl_id, GOAL_PWM)
        check(f"read Goal PWM of {dxl_id}", result, error, packet)
        seen[f"goal_after_mode_change_{dxl_id}"] = goal
        result, error = packet.write2ByteTxRx(port, dxl_id, GOAL_PWM, 0)
        check(f"zero Goal PWM {dxl_id}", result, error, packet)
        result, error = packet.write1ByteTxRx(port, dxl_id, TORQUE_ENABLE, 1)
        check(f"torque on {dxl_id}", result, error, packet)
    # An out-of-range write is refused by the servo itself.
    result, error = packet.write2ByteTxRx(port, right, GOAL_PWM, 1000)
    seen["out_of_range"] = packet.getRxPacketError(error) if result == COMM_SUCCESS else packet.getTxRxResult(result)
    sync_write = GroupSyncWrite(port, packet, GOAL_PWM, 2)
    for dxl_id in (right, left):
        sync_write.addParam(dxl_id, [300 & 0xFF, 300 >> 8])
    result = sync_write.txPacket()
    check("sync write Goal PWM", result, 0, packet)
    time.sleep(0.3)
    sync_read = GroupSyncRead(port, packet, PRESENT_VELOCITY, 8)
    for dxl_id in (right, left):
        sync_read.addParam(dxl_id)
    result = sync_read.txRxPacket()
    check("sync read velocity and position", result, 0, packet)
    for dxl_id in (right, left):
        velocity = sync_read.getData(dxl_id, PRESENT_VELOCITY, 4)
        position = sync_read.getData(dxl_id, PRESENT_POSITION, 4)
        seen[f"velocity_{dxl_id}"] = velocity - (1 << 32) if velocity >= 1 << 31 else velocity
        seen[f"position_{dxl_id}"] = position - (1 << 32) if position >= 1 << 31 else position
    voltage, result, error = packet.read2ByteTxRx(port, right, PRESENT_INPUT_VOLTAGE)
    check("read input voltage", result, error, packet)
    seen["input_voltage"] = voltage
    for dxl_id in (right, left):
        result, error = packet.write1ByteTxRx(port, dxl_id, TORQUE_ENABLE, 0)
        check(f"torque off {dxl_id}", result, error, packet)
    port.closePort()
    print(json.dumps(seen))


if __name__ == "__main__":
    main()
