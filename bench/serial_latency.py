"""Serial: command-to-PWM latency in simulated time (simavr, real .hex) against the frame's own
wire time at 250 000 baud — the floor no firmware can beat."""

from __future__ import annotations

from bench.core import Result, bench, percentile
from protocol import serial as ps
from protocol import serial_messages as sm

CMD = "python -m bench.run serial"
BAUD = 250_000
STEP_S = 20e-6  # observation resolution
TRIALS = 20


@bench("serial")
def serial_latency() -> list[Result]:
    from sim_harness.link import FrameLink
    from sim_harness.simavr import SimavrTarget

    frame_len = len(ps.encode_frame(sm.SetWheelSpeeds(300, 300), 0))
    wire_s = frame_len * 10 / BAUD
    latencies = []
    with SimavrTarget() as target, FrameLink(target) as link:
        link.step(0.05)  # boot
        for trial in range(TRIALS):
            # alternate 0 -> +300 -> 0 so every command changes the PWM; offset the send phase
            speed = 300 if trial % 2 == 0 else 0
            link.step(0.02 + 0.00037 * trial)
            before = target.ground_truth().pwm
            t0 = target.ground_truth().t_s
            link.send(sm.SetWheelSpeeds(speed, speed))
            while True:
                gt = link.step(STEP_S)
                if gt.pwm[0] != before[0] or gt.t_s - t0 > 0.05:
                    break
            latencies.append(gt.t_s - t0)
            link.step(0.1)  # settle, well inside the 200 ms command watchdog
    p50, mx = percentile(latencies, 50) * 1e3, max(latencies) * 1e3
    note = f"{frame_len}-byte set_wheel_speeds frame: {wire_s * 1e3:.3f} ms on the wire; {TRIALS} trials"
    return [
        Result("serial.cmd_to_pwm_latency_p50", p50, "ms", wire_s * 1e3, CMD, note),
        Result("serial.cmd_to_pwm_latency_max", mx, "ms", wire_s * 1e3, CMD, note),
    ]
