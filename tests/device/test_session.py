"""The host's link and device session against the device: handshake, configuration, clock sync,
reconnection after an unplug, and the same code over a socket:// URL."""

import socket
import threading
import time

import pytest
import serial

from host.acquire.link import Link, LinkError, open_port
from host.acquire.session import DeviceSession
from protocol import ParamError, params

pytestmark = pytest.mark.device


def test_handshake_configuration_and_timesync(device_factory):
    dev = device_factory()
    samples = []
    link = Link(dev.port)
    session = DeviceSession(link, on_samples=lambda block: samples.extend(block.messages()))
    with link:
        info = session.handshake()
        assert set(info.params) == {p.name for p in params.PARAMS}
        assert info.uid != 0 and info.autopilot_version["vendor_id"] == 0x1B4F
        assert session.set_param("IMU_ODR_HZ", 200) == 200
        with pytest.raises(ParamError, match="IMU_GYRO_FSR = 300 is not allowed"):
            session.set_param("IMU_GYRO_FSR", 300)  # refused before it is sent
        session.set_stream(0)
        time.sleep(0.5)
        session.set_stream(-1)
        sync = session.timesync()
        assert 0 <= sync["rtt_s"] < 0.5
    assert len(samples) > 50
    # 200 Hz on the chip's own clock: the MPU-9250's PLL is within +-1 % of the board's crystal
    assert abs(samples[-1].time_usec - samples[-2].time_usec - 5_000) <= 0.011 * 5_000


def test_the_link_reconnects_after_an_unplug(device_factory):
    dev = device_factory(speed=1, faults="unplug=2s/0.5s", needs_emulator=True)
    states = []
    link = Link(dev.port, on_state=lambda up, gap: states.append((up, gap)))
    session = DeviceSession(link)
    with link:
        session.wait_heartbeat()
        time.sleep(3.5)
        assert link.counters.reconnects >= 1
        assert [up for up, _ in states][:2] == [False, True]
        gap = states[1][1]
        assert gap.end - gap.start >= 0.1
        session.wait_heartbeat()  # the same session goes on


def test_a_socket_url_works_like_a_port(device_factory):
    dev = device_factory()
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = serial.serial_for_url(dev.port, timeout=0.01)
    done = threading.Event()

    def bridge():
        conn, _ = server.accept()
        conn.settimeout(0.01)
        while not done.is_set():
            data = port.read(4096)
            if data:
                conn.sendall(data)
            try:
                back = conn.recv(4096)
                if back:
                    port.write(back)
            except socket.timeout:
                pass
        conn.close()

    thread = threading.Thread(target=bridge, daemon=True)
    thread.start()
    link = Link(f"socket://127.0.0.1:{server.getsockname()[1]}")
    with link:
        info = DeviceSession(link).handshake()
    assert info.params["IMU_ODR_HZ"] == 100
    done.set()
    thread.join(timeout=5)
    port.close()
    server.close()


def test_opening_at_1200_baud_is_refused():
    with pytest.raises(LinkError, match="bootloader"):
        open_port("/dev/ttyACM0", 1200)
