"""Unit tests of bridge/lockstep.py: the lockstep state machine and the arm watchdog.

Time is a plain number here: the machine reads no clock, so every scenario is
exact. Frames are 5 ms of simulated time (``DT_US``).
"""

from __future__ import annotations

import math

import pytest

from bridge.lockstep import (
    Action,
    ArmWatchdog,
    Decision,
    Lockstep,
    LockstepConfig,
    LockstepConfigError,
    Mode,
    OnTimeout,
    Reason,
)

DT_US = 5000


def strict(**kw) -> Lockstep:
    return Lockstep(LockstepConfig(mode=Mode.STRICT, **kw))


def px4(**kw) -> Lockstep:
    kw.setdefault("speed_factor", 1.0)
    return Lockstep(LockstepConfig(mode=Mode.PX4, **kw))


def answer(lock: Lockstep, t_us: int, *, torques: bool = True) -> None:
    lock.actuators_received(t_us)
    if torques:
        lock.torques_received(t_us)


# ------------------------------------------------------------------ config


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"frame_period_us": 0}, "frame_period_us"),
        ({"speed_factor": 0.0}, "speed_factor"),
        ({"speed_factor": -1.0}, "speed_factor"),
        ({"mode": "px4", "speed_factor": None}, "finite speed_factor"),
        ({"mode": "px4", "speed_factor": math.inf}, "finite speed_factor"),
        ({"timeout_s": 0.0}, "timeout_s"),
        ({"timeout_s": math.inf}, "timeout_s"),
        ({"max_unanswered": 0}, "max_unanswered"),
        ({"max_lag_s": -1.0}, "max_lag_s"),
        ({"mode": "lax"}, "lax"),
    ],
)
def test_config_refuses(kw: dict, match: str) -> None:
    with pytest.raises((LockstepConfigError, ValueError), match=match):
        LockstepConfig(**kw)


def test_wall_period_is_frame_period_over_speed_factor() -> None:
    assert LockstepConfig(speed_factor=2.0).wall_period_s == pytest.approx(0.0025)
    assert LockstepConfig().wall_period_s == 0.0
    assert LockstepConfig(speed_factor=math.inf).wall_period_s == 0.0


def test_frame_times_must_increase() -> None:
    lock = strict()
    lock.frame_sent(t_us=0, wall_s=0.0)
    with pytest.raises(LockstepConfigError, match="not after"):
        lock.frame_sent(t_us=0, wall_s=0.1)


# ------------------------------------------------------------------ strict


def test_strict_steps_before_the_first_frame() -> None:
    assert strict().poll(0.0) == Decision(Action.STEP, Reason.READY)


@pytest.mark.parametrize(
    ("actuators", "torques", "expected"),
    [
        (False, False, Reason.ANSWERS),
        (True, False, Reason.TORQUES),
        (False, True, Reason.ACTUATORS),
        (True, True, Reason.READY),
    ],
)
def test_strict_needs_both_answers(actuators: bool, torques: bool, expected: Reason) -> None:
    # Given frame 1 sent at wall 10 s
    lock = strict()
    lock.frame_sent(t_us=DT_US, wall_s=10.0)
    # When some of its answers arrive
    if actuators:
        lock.actuators_received(DT_US)
    if torques:
        lock.torques_received(DT_US)
    # Then it steps only with both; otherwise it waits for what is missing, up to the timeout
    d = lock.poll(10.001)
    if expected is Reason.READY:
        assert d.action is Action.STEP
    else:
        assert (d.action, d.reason, d.until_s) == (Action.WAIT, expected, 11.0)
    assert lock.missing() is expected


def test_strict_without_torques_needs_only_actuators() -> None:
    lock = strict(require_torques=False)
    lock.frame_sent(t_us=0, wall_s=0.0)
    lock.actuators_received(0)
    assert lock.poll(0.0).action is Action.STEP


def test_strict_ignores_answers_to_older_frames() -> None:
    lock = strict()
    lock.frame_sent(t_us=0, wall_s=0.0)
    answer(lock, 0)
    lock.frame_sent(t_us=DT_US, wall_s=0.001)
    answer(lock, 0)  # late duplicate of frame 0
    assert lock.poll(0.002).action is Action.WAIT
    answer(lock, DT_US)
    assert lock.poll(0.002).action is Action.STEP


def test_strict_times_out_once_then_the_shell_decides() -> None:
    lock = strict(timeout_s=1.0)
    lock.frame_sent(t_us=0, wall_s=5.0)
    assert lock.poll(5.999).action is Action.WAIT
    assert lock.poll(6.0) == Decision(Action.TIMEOUT, Reason.STALL)
    assert lock.stats.timeouts == 1 and lock.degraded
    # a second poll does not report the same stall again
    assert lock.poll(6.5).action is not Action.TIMEOUT
    assert lock.stats.timeouts == 1


def test_strict_start_timeout_covers_only_the_wait_for_the_first_answer() -> None:
    # Given a controller that holds frame 0 back until it is armed (the start gate)
    lock = strict(timeout_s=1.0, start_timeout_s=60.0)
    lock.frame_sent(t_us=0, wall_s=0.0)
    assert lock.poll(30.0) == Decision(Action.WAIT, Reason.ANSWERS, 60.0)
    lock.actuators_received(0)  # a gated controller may answer the motors (off) first
    assert lock.poll(30.0) == Decision(Action.WAIT, Reason.TORQUES, 60.0)
    answer(lock, 0)
    assert lock.poll(30.0).action is Action.STEP
    # then every later stall gets the ordinary timeout
    lock.frame_sent(t_us=DT_US, wall_s=30.0)
    assert lock.poll(31.0) == Decision(Action.TIMEOUT, Reason.STALL)


def test_strict_failsafe_free_runs_at_real_time_until_answered() -> None:
    lock = strict(on_timeout=OnTimeout.FAILSAFE, timeout_s=1.0)
    lock.frame_sent(t_us=0, wall_s=0.0)
    assert lock.poll(1.0).action is Action.TIMEOUT
    assert lock.poll(1.0).action is Action.STEP  # degraded: no further waiting for answers
    lock.frame_sent(t_us=DT_US, wall_s=1.0)
    d = lock.poll(1.001)
    assert (d.action, d.reason, d.until_s) == (Action.WAIT, Reason.PACE, pytest.approx(1.005))
    assert lock.poll(1.005).action is Action.STEP
    lock.frame_sent(t_us=2 * DT_US, wall_s=1.005)
    # When the peer answers the current frame, strict lockstep resumes
    answer(lock, 2 * DT_US)
    assert not lock.degraded
    lock.frame_sent(t_us=3 * DT_US, wall_s=1.006)
    assert lock.poll(1.5).reason is Reason.ANSWERS
    assert lock.stats.timeouts == 1


def test_strict_paced_by_speed_factor() -> None:
    lock = strict(speed_factor=2.0)  # 5 ms of sim per 2.5 ms of wall
    lock.frame_sent(t_us=0, wall_s=0.0)
    answer(lock, 0)
    assert lock.poll(0.001) == Decision(Action.WAIT, Reason.PACE, pytest.approx(0.0025))
    assert lock.poll(0.0025).action is Action.STEP
    # the target advances from the previous target, not from when the frame left
    lock.frame_sent(t_us=DT_US, wall_s=0.0030)
    answer(lock, DT_US)
    assert lock.poll(0.0049).until_s == pytest.approx(0.005)


def test_pacing_reanchors_instead_of_catching_up() -> None:
    lock = strict(speed_factor=1.0, max_lag_s=0.1)
    lock.frame_sent(t_us=0, wall_s=0.0)
    answer(lock, 0)
    lock.frame_sent(t_us=DT_US, wall_s=2.0)  # 2 s late (e.g. a slow peer)
    answer(lock, DT_US)
    assert lock.poll(2.001).until_s == pytest.approx(2.005)


def test_unpaced_strict_runs_as_fast_as_the_answers() -> None:
    lock = strict()
    for k in range(100):
        lock.frame_sent(t_us=k * DT_US, wall_s=k * 1e-5)
        answer(lock, k * DT_US)
        assert lock.poll(k * 1e-5).action is Action.STEP
    assert (lock.stats.frames, lock.stats.answers, lock.stats.torque_answers) == (100, 100, 100)
    assert lock.stats.sim_time_us == 99 * DT_US


# --------------------------------------------------------------------- px4


def run_px4(lock: Lockstep, n: int, answers: set[int], *, wall0: float = 0.0) -> float:
    """Drive ``n`` frames at the paced rate; answer frames in ``answers``. Returns wall time."""
    wall = wall0
    for k in range(n):
        while True:
            d = lock.poll(wall)
            if d.action is Action.STEP:
                break
            if d.action is Action.WAIT:
                wall = d.until_s
        lock.frame_sent(t_us=k * DT_US, wall_s=wall)
        if k in answers:
            lock.actuators_received(k * DT_US)
    return wall


def test_px4_never_blocks_before_the_first_answer() -> None:
    # Given a PX4 silent for 2 s of frames (booting), paced at real time
    lock = px4(max_unanswered=5)
    wall = run_px4(lock, 400, set())
    # Then no brake, no timeout, and the wall clock only paced it
    assert lock.stats.brakes == 0 and lock.stats.timeouts == 0
    assert wall == pytest.approx(399 * 0.005)
    assert lock.stats.unanswered == 400


def test_px4_brake_never_fires_against_a_peer_answering_every_frame() -> None:
    lock = px4(max_unanswered=1)
    run_px4(lock, 1000, set(range(1000)))
    assert lock.stats.brakes == 0 and lock.stats.timeouts == 0
    assert lock.stats.max_unanswered_seen == 1


def test_px4_brake_tolerates_a_peer_answering_every_kth_frame() -> None:
    lock = px4(max_unanswered=4)
    run_px4(lock, 1000, set(range(0, 1000, 4)))
    assert lock.stats.brakes == 0


def test_px4_brakes_when_too_many_frames_are_unanswered_and_releases_on_an_answer() -> None:
    lock = px4(max_unanswered=3, timeout_s=1.0)
    wall = run_px4(lock, 4, {0})  # answered once, then 3 silent frames
    wall += 0.005
    d = lock.poll(wall)
    assert lock.stats.unanswered == 3 and d.action is Action.STEP
    lock.frame_sent(t_us=4 * DT_US, wall_s=wall)  # 4 unanswered now
    wall += 0.005
    d = lock.poll(wall)
    assert (d.action, d.reason, d.until_s) == (Action.WAIT, Reason.BRAKE, pytest.approx(wall + 1))
    assert lock.stats.brakes == 1
    assert lock.poll(wall + 0.5).action is Action.WAIT
    assert lock.stats.brakes == 1  # one engagement, however often polled
    lock.actuators_received(0)  # any actuator message resets the counter, even an old time
    assert lock.stats.unanswered == 0
    assert lock.poll(wall + 0.5).action is Action.STEP


def test_px4_brake_times_out_then_free_runs_until_the_peer_answers() -> None:
    lock = px4(max_unanswered=2, timeout_s=1.0)
    wall = run_px4(lock, 4, {0})  # 3 unanswered
    wall += 0.005
    assert lock.poll(wall).reason is Reason.BRAKE
    assert lock.poll(wall + 1.0) == Decision(Action.TIMEOUT, Reason.STALL)
    assert lock.stats.timeouts == 1 and lock.degraded
    # the brake is disarmed: a silent peer no longer holds the plant
    assert lock.poll(wall + 1.0).action is Action.STEP
    for k in range(4, 50):
        lock.frame_sent(t_us=k * DT_US, wall_s=wall + 1.0 + k * 0.005)
    assert lock.poll(wall + 2.0).action is Action.STEP
    lock.actuators_received(49 * DT_US)
    assert not lock.degraded


def test_px4_reset_on_reconnect_disarms_the_brake() -> None:
    lock = px4(max_unanswered=2)
    wall = run_px4(lock, 10, {0, 1})
    lock.reset()
    assert lock.stats.unanswered == 0
    for k in range(10, 20):
        lock.frame_sent(t_us=k * DT_US, wall_s=wall + k)
        assert lock.poll(wall + k + 1).action is Action.STEP


def test_px4_waits_for_pace_before_braking() -> None:
    lock = px4(speed_factor=1.0)
    lock.frame_sent(t_us=0, wall_s=0.0)
    assert lock.poll(0.001) == Decision(Action.WAIT, Reason.PACE, pytest.approx(0.005))


# ----------------------------------------------------------------- watchdog


def test_watchdog_is_stale_before_any_command_without_counting_an_episode() -> None:
    dog = ArmWatchdog(max_age_us=10_000)
    assert dog.update(0) and dog.episodes == 0


def test_watchdog_counts_each_fresh_to_stale_transition_once() -> None:
    # Given commands answering frames 0..4, then silence, then commands again
    dog = ArmWatchdog(max_age_us=10_000)
    verdicts = []
    for k in range(20):
        t = k * DT_US
        if k < 5 or k >= 12:
            dog.command_received(t)
        verdicts.append(dog.update(t))
    # Then stale from the frame older than 10 ms until the next command
    assert verdicts == [False] * 7 + [True] * 5 + [False] * 8
    assert dog.episodes == 1


def test_watchdog_age_is_inclusive_and_older_commands_do_not_refresh() -> None:
    dog = ArmWatchdog(max_age_us=10_000)
    dog.command_received(20_000)
    dog.command_received(0)  # older, out of order
    assert not dog.update(30_000)
    assert dog.update(30_001)


def test_watchdog_refuses_a_negative_age() -> None:
    with pytest.raises(LockstepConfigError, match="max_age_us"):
        ArmWatchdog(max_age_us=-1)


def test_strict_unlimited_start_wait_holds_frame_0_only() -> None:
    # Given a plant that waits for frame 0's answer as long as it takes (a hand-started plant)
    lock = strict(timeout_s=1.0, start_timeout_s=math.inf)
    lock.frame_sent(t_us=0, wall_s=0.0)
    # Then a day later it still waits, without a timeout
    assert lock.poll(86_400.0) == Decision(Action.WAIT, Reason.ANSWERS, math.inf)
    assert lock.stats.timeouts == 0
    answer(lock, 0)
    # and once frame 0 is answered, a reconnecting peer gets the ordinary timeout
    lock.frame_sent(t_us=DT_US, wall_s=86_400.0)
    lock.reset()
    assert lock.poll(86_401.0) == Decision(Action.TIMEOUT, Reason.STALL)
