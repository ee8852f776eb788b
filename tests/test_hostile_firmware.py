"""The firmware under a PARAM_SET flood (issue 30, N5), in the host build and the ARM image under
unicorn: a change that comes while the MPU-9250 is still being configured for the one before is
configured in its turn, so the chip always ends at the settings the firmware scales and times its
samples by, and says it does (PARAM_VALUE). (The chip kept an earlier range while the samples were
scaled by the last one.)"""

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_emu import arm
from helpers import Bench, of_type
from protocol.sensors import gyro_scale

FLOOD = 300


def flooded(build, request, name, walk, last):
    """A streaming board given FLOOD PARAM_SETs of `name` at once, walking through `walk` and
    leaving it at `last`; what it sent in the next 1.5 s."""
    bench = Bench()
    if build == "arm":
        arm.ArmCpu(request.getfixturevalue("arm_image"), bench.native)  # skips without arm-none-eabi-gcc
    bench.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 105, 0, seconds=0.5)
    values = (walk * FLOOD)[:FLOOD - 1] + [last]
    bench.send(*[mavlink.MAVLink_param_set_message(1, 200, name.encode(), v, mavlink.MAV_PARAM_TYPE_UINT16)
                 for v in values])
    msgs = bench.run(1.5)
    echoes = [m.param_value for m in of_type(msgs, "PARAM_VALUE")]
    assert len(echoes) == FLOOD and echoes[-1] == last  # every change said, the last one last
    return bench, msgs


@pytest.mark.parametrize("build", ["host", pytest.param("arm", marks=pytest.mark.arm)])
def test_a_gyro_range_flood_leaves_the_chip_at_the_range_the_samples_are_scaled_by(build, request):
    bench, msgs = flooded(build, request, "IMU_GYRO_FSR", [2000, 1000, 500], 250)
    assert bench.native.chip_config().gyro_scale == pytest.approx(gyro_scale(250), rel=1e-6)  # the chip model keeps it in float32
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for m in of_type(msgs, "HIGHRES_IMU")[-50:]])
    counts = gyro / gyro_scale(250)
    assert np.abs(counts - np.round(counts)).max() < 1e-3
    assert bench.board.params_in_force()["IMU_GYRO_FSR"] == 250


@pytest.mark.parametrize("build", ["host", pytest.param("arm", marks=pytest.mark.arm)])
def test_a_rate_flood_leaves_the_chip_at_the_rate_the_samples_are_timed_by(build, request):
    bench, msgs = flooded(build, request, "IMU_ODR_HZ", [100, 200, 50], 125)
    assert bench.native.chip_config().imu_nominal_usec == 8000
    t = np.array([m.time_usec for m in of_type(msgs, "HIGHRES_IMU")[-50:]])
    assert 7_900 < np.median(np.diff(t)) < 8_100
    assert bench.board.params_in_force()["IMU_ODR_HZ"] == 125
