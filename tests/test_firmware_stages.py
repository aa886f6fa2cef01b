"""The firmware step's stages driven alone (flightstack/firmware.py, `Firmware.step`).

Each stage is called on a freshly built vehicle with a constructed input and its result
checked (that `step`, their sequence, flies as before is the bit-identity of `sim --firmware`).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from comms.busframe import NeighbourState
from comms.hil import ImuMsg, TruthMsg, speed_from_hil_command
from flightstack.autopilot import Mode
from flightstack.distributed import LAW_SOLO
from flightstack.firmware import DT_MAX_S, Firmware
from flightstack.kernels import firmware_kernel
from mixers.vehicle import MAG_FIELD_W


@pytest.fixture(scope="module")
def kern():
    """The firmware's kernels, plain Python (no compile step)."""
    return firmware_kernel(False)


def _firmware(scn, kern, i=0, **fw_fields) -> Firmware:
    """Vehicle ``i`` of ``scn`` (with ``[firmware]`` fields replaced), ideal sensors, 1 s."""
    if fw_fields:
        scn = replace(scn, firmware=replace(scn.firmware, **fw_fields))
    return Firmware(scn, i, kern, noise=False, duration_s=1.0)


def _imu(t_usec: int, g: float = 9.81) -> ImuMsg:
    """A HIL_SENSOR at rest: the accelerometer reads +g up, no rotation."""
    return ImuMsg(t_usec, np.array([0.0, 0.0, g]), np.zeros(3), np.array(MAG_FIELD_W), 0.0)


def test_outputs_disarmed_give_zero_commands(paper_scenario, kern):
    """GIVEN a disarmed vehicle WHEN the output stage gets a finite rotor-speed command THEN
    the HIL controls, the rotor model's input and the normalised outputs are zero and every
    PWM channel sits at its minimum."""
    fw = _firmware(paper_scenario, kern)
    fw.armed = False
    controls, valid = fw.outputs(np.full(4, 0.5 * (fw.omega_min + fw.omega_max)), 0.004)
    assert valid
    assert np.array_equal(controls, np.zeros(4))
    assert np.array_equal(fw.omega_cmd, np.zeros(4))
    assert np.array_equal(fw.out_norm, np.zeros(4))
    assert np.array_equal(fw.pwm_us, np.full(4, fw.out_p.pwm_min_us))


def test_outputs_armed_in_posctl_idle_and_nan_is_invalid(paper_scenario, kern):
    """GIVEN an armed vehicle WHEN in POSCTL THEN the controls are zero and the rotor model
    idles at the zero command's speed; WHEN the command holds a NaN THEN it is reported invalid
    and the rotors stop."""
    fw = _firmware(paper_scenario, kern)
    fw.armed, fw.mode = True, Mode.POSCTL
    controls, valid = fw.outputs(np.full(4, fw.omega_max), 0.004)
    assert valid and np.array_equal(controls, np.zeros(4))
    assert np.array_equal(fw.omega_cmd, speed_from_hil_command(np.zeros(4), fw.omega_min,
                                                               fw.omega_max))
    fw.mode = Mode.FORMATION
    controls, valid = fw.outputs(np.array([np.nan, 1.0, 1.0, 1.0]), 0.004)
    assert not valid
    assert np.array_equal(controls, np.zeros(4)) and np.array_equal(fw.omega_cmd, np.zeros(4))


def test_observe_grounded_resets_the_estimates(paper_scenario, kern):
    """GIVEN observers carrying nonzero estimates WHEN the observer stage runs grounded THEN
    the disturbance estimates are zero (returned and kept); airborne THEN they integrate."""
    fw = _firmware(paper_scenario, kern)
    fw.observe(fw.estimate(_imu(1_000_000)), grounded=False)   # the first step initialises
    est = fw.estimate(_imu(1_004_000))
    fw.d_hat, fw.tau_d_hat = np.full(3, 2.0), np.full(3, 0.1)
    dist = fw.observe(est, grounded=True)
    assert np.array_equal(dist.d_hat, np.zeros(3))
    assert np.array_equal(dist.tau_d_hat, np.zeros(3))
    assert np.array_equal(fw.d_hat, np.zeros(3)) and np.array_equal(fw.tau_d_hat, np.zeros(3))
    fw.omega_est = np.zeros(4)   # rotors stopped in the air: the observer sees the free fall
    dist = fw.observe(fw.estimate(_imu(1_008_000)), grounded=False)
    assert np.all(np.isfinite(dist.d_hat)) and np.abs(dist.d_hat).max() > 0.0


def test_estimate_with_truth_returns_the_truth(paper_scenario, kern):
    """GIVEN ``firmware.attitude = estimator = "truth"`` and a HIL_STATE_QUATERNION WHEN the
    estimation stage runs THEN the estimate is the truth (copies, not the message's arrays)."""
    fw = _firmware(paper_scenario, kern, attitude="truth", estimator="truth")
    truth = TruthMsg(2_000_000, np.array([0.1, -0.2, 0.3]), np.zeros(3),
                     np.array([1.0, 2.0, 3.0]), np.array([0.5, 0.0, -0.5]))
    fw.on_message(truth)
    est = fw.estimate(_imu(2_000_000))
    assert np.array_equal(est.Theta, truth.Theta) and est.Theta is not truth.Theta
    assert np.array_equal(est.p_W, truth.p_W) and np.array_equal(est.v_W, truth.v_W)
    assert est.t == 2.0 and est.first and est.dt == fw.dt_nominal
    assert np.array_equal(est.Theta_dot, np.zeros(3))


def test_estimate_clamps_dt(paper_scenario, kern):
    """GIVEN a first HIL_SENSOR WHEN the next comes 1 s later THEN its dt is clamped to
    DT_MAX_S (the first step uses the nominal period)."""
    fw = _firmware(paper_scenario, kern)
    assert fw.estimate(_imu(0)).dt == fw.dt_nominal
    est = fw.estimate(_imu(1_000_000))
    assert est.dt == DT_MAX_S and not est.first


def test_setpoint_in_hold_is_a_still_virtual_leader(paper_scenario, kern):
    """GIVEN a vehicle entering HOLD WHEN the setpoint stage runs THEN the law is LAW_SOLO, the
    target is still, and every other vehicle sits on its slot behind the virtual leader."""
    fw = _firmware(paper_scenario, kern, i=1)
    fw.set_mode(Mode.HOLD, 0.0)
    est = fw.estimate(_imu(0))
    sp = fw.setpoint(est, fw.take_neighbours({}, est))
    assert sp.vcfg.law == LAW_SOLO
    assert np.array_equal(sp.v_t, np.zeros(3)) and np.array_equal(sp.a_t, np.zeros(3))
    h = fw.vcfg.h
    assert np.array_equal(sp.p_t, fw.last_p - h[1])
    for j in (0, 2, 3):
        assert np.array_equal(sp.p_form[j], sp.p_t + h[j])
    assert np.array_equal(sp.p_form[1], est.p_W)


def test_take_neighbours_fills_the_known_tables(paper_scenario, kern):
    """GIVEN a fresh message of vehicle 2 WHEN the bus intake runs at the first position step
    THEN its state and terms are in the known tables, its link is fresh, and this vehicle's
    estimate is in its own row."""
    fw = _firmware(paper_scenario, kern)
    est = fw.estimate(_imu(0))
    nb = NeighbourState(2, -1, 0.0, (1.0, 2.0, 3.0), (0.1, 0.2, 0.3), (0.0, 0.0, 1.0),
                        (0.0, 1.0, 0.0), 1)
    assert fw.take_neighbours({2: nb}, est) == []
    assert np.array_equal(fw.p_known[2], [1.0, 2.0, 3.0])
    assert np.array_equal(fw.v_known[2], [0.1, 0.2, 0.3])
    assert np.array_equal(fw.r_all[2], [0.0, 0.0, 1.0]) and np.array_equal(fw.x_all[2],
                                                                              [0.0, 1.0, 0.0])
    assert fw.link_state == {2: "fresh"}
    assert np.array_equal(fw.p_known[0], est.p_W)


def test_control_stages_change_nothing(paper_scenario, kern):
    """GIVEN a setpoint and the disturbance estimates WHEN the position and attitude laws run
    twice THEN they give the same results and leave the firmware's state as it was."""
    fw = _firmware(paper_scenario, kern)
    est = fw.estimate(_imu(0))
    dist = fw.observe(est, grounded=False)
    sp = fw.setpoint(est, fw.take_neighbours({}, est))
    before = (fw.in_any, fw.in_obs, fw.slide.copy(), fw.r_all.copy(), fw.x_all.copy(),
              fw.u_ff.copy(), fw.filt_x.copy(), fw.filt_xd.copy())
    po1, po2 = fw.position_control(sp), fw.position_control(sp)
    at1, at2 = fw.attitude_control(est, dist), fw.attitude_control(est, dist)
    for a, b in ((po1, po2), (at1, at2)):
        for x, y in zip(a, b, strict=True):
            assert np.array_equal(x, y)
    after = (fw.in_any, fw.in_obs, fw.slide, fw.r_all, fw.x_all, fw.u_ff, fw.filt_x,
             fw.filt_xd)
    for x, y in zip(before, after, strict=True):
        assert np.array_equal(x, y)
    assert np.all(np.isfinite(at1.omega_cmd))

