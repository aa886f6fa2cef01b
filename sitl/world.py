"""The SITL's world: N quadrotor plants, their sensors, the leader, the obstacle, disturbances.

Owns simulated time. One lockstep step ``k`` (period ``dt``, the scenario's control period):

1. :meth:`World.samples` gives what each vehicle senses at ``t_k`` (IMU every step, GPS at its
   rate, the leader and the obstacle at the world rate, the ground truth) in the paper's frames;
2. the vehicles answer with rotor speed commands;
3. :meth:`World.step` integrates the plants to ``t_{k+1}`` with the commands held (RK4 at the
   plant step, exactly as :func:`flightstack.chain.fly` does).

No I/O: :mod:`sitl.server` carries the samples over MAVLink, :mod:`flightstack.replay` in
memory. The plant, world signals and grids come from :func:`flightstack.chainsetup.build`, so
``sim``, the replay and ``run`` fly one definition of the scenario.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flightstack.chainsetup import build
from flightstack.chunklog import ChunkedLog
from flightstack.kernels import kernel
from sitl.sensors import GpsSample, ImuSample, SensorSuite, load_sensors

#: Ground-truth channels the world records at every telemetry sample.
TRUTH_FIELDS = ("t", "p_W", "v_W", "Theta", "omega", "d_W", "tau_d", "p_t", "v_t", "p_o",
                "u_applied_W", "thrust", "tau_applied_B")


@dataclass
class VehicleSample:
    """Everything vehicle i receives at one step (world ENU / body FLU, SI)."""

    t_usec: int
    imu: ImuSample
    gps: GpsSample | None
    leader: tuple[np.ndarray, np.ndarray, np.ndarray] | None   # p_t, v_t, a_t
    obstacles: list                   # (id, centre) of each obstacle within sensor range
    truth_p_W: np.ndarray
    truth_v_W: np.ndarray
    truth_Theta: np.ndarray
    truth_w_B: np.ndarray
    truth_a_W: np.ndarray


class World(ChunkedLog):
    """The scenario's plants and world signals, stepped in lockstep."""

    def __init__(self, scn, *, duration_s: float | None = None, noise: bool | None = None,
                 compiled: bool = True, ground: bool | None = None) -> None:
        built = build(scn, duration_s=duration_s)
        self.state, self.cfg, self.traj, self.plant = (built.state0, built.cfg, built.traj,
                                                       built.plant)
        self.apf, self.n_log, self.info = built.apf, built.n_log, built.info
        self.scn = scn
        self.n = self.state.p_W.shape[0]
        self.dt = self.cfg.dt_control
        self.k = 0
        self.kern = kernel(compiled)
        sp = scn.sitl
        self.noise = sp.noise if noise is None else bool(noise)
        self.ground = sp.ground if ground is None else bool(ground)
        #: velocity the ground took away at the last contact (touchdown), m/s, world
        self._contact_dv_W = np.zeros((self.state.p_W.shape[0], 3))
        model = load_sensors(scn.vehicle_file)
        self.sensor_model = model
        self.suites = [SensorSuite(model, sp.seed, i, self.noise, sp.home_alt_m)
                       for i in range(self.n)]
        self.gps_every = max(1, round(1.0 / (sp.gps_rate_hz * self.dt)))
        self.world_every = max(1, round(1.0 / (sp.world_rate_hz * self.dt)))
        self.obstacle_range = sp.obstacle_range_m
        self.log = {name: np.zeros(self._shape(name)) for name in TRUTH_FIELDS}
        self.n_logged = 0      # samples in self.log (since the last flush to the record sink)
        self.n_recorded = 0    # samples recorded in all
        self.sink = None
        self._work = np.empty((6, self.n, 3))   # the disturbance rows of the RK4 steps
        self._d_W = np.empty((self.n, 3))         # _disturbance_now's rows
        self._tau_d = np.empty((self.n, 3))
        self._g_W = np.array([0.0, 0.0, self.plant.g])

    def _shape(self, name: str) -> tuple[int, ...]:
        n, m = self.n_log, self.n
        return {"t": (n,), "omega": (n, m, 4), "thrust": (n, m), "p_t": (n, 3),
                "v_t": (n, 3), "p_o": (n, self.traj.obs.shape[1], 3)}.get(name, (n, m, 3))

    @property
    def n_steps(self) -> int:
        """Number of physics steps of the flight (samples are ``n_steps + 1``)."""
        return self.cfg.n_steps

    @property
    def t(self) -> float:
        """Simulated time of the current sample, s."""
        return self.k * self.dt

    @property
    def t_usec(self) -> int:
        """Simulated time of the current sample, integer microseconds (HIL time_usec)."""
        return int(round(self.k * self.dt * 1e6))

    def _disturbance_now(self) -> tuple[np.ndarray, np.ndarray]:
        """The disturbance force and torque of every vehicle at ``t_k``, (N, 3) each, in
        buffers refilled per call (read only until the next call)."""
        base = 2 * self.k * self.cfg.substeps
        self._d_W[...] = self.traj.d_half[base]
        self._tau_d[...] = self.traj.taud_half[base]
        return self._d_W, self._tau_d

    def samples(self) -> list[VehicleSample]:
        """What every vehicle senses at the current sample ``t_k`` (noise drawn here, in order)."""
        k = self.k
        st = self.state
        d_W, _tau_d = self._disturbance_now()
        f_W = self.kern.specific_force_W(st, d_W, self.plant)
        if self.ground:
            f_W = self._ground_reaction(st, f_W, self.plant.g)
            # the touchdown's impulse, spread over the step that absorbed it (an accelerometer
            # integrates it; without it the estimate keeps the touchdown speed)
            f_W = f_W + self._contact_dv_W / self.dt
        world = k % self.world_every == 0
        gps = k % self.gps_every == 0
        obs = self.traj.obs[k]
        leader = None
        if world:   # distances to each obstacle's surface, as the APF measures them
            d_obs = self.kern.obstacle_surface_distances(st.p_W, obs)
            # one copy of the leader's state for every vehicle (the encoders only read it)
            leader = (self.traj.p_t[k].copy(), self.traj.v_t[k].copy(),
                      self.traj.a_t[k].copy())
        t_usec = self.t_usec
        rotation_matrix, euler_rate_matrix = self.kern.rotation_matrix, self.kern.euler_rate_matrix
        # one copy of each truth table per step (rows of it go to the samples: nothing writes
        # them, the next step's state is new arrays) and the kinematic accelerations at once
        p_W, v_W, Th_all = st.p_W.copy(), st.v_W.copy(), st.Theta.copy()
        a_W = f_W - self._g_W
        out = []
        for i in range(self.n):
            Theta = Th_all[i]
            R_WB = rotation_matrix(Theta)
            w_B = euler_rate_matrix(Theta) @ st.Theta_dot[i]
            suite = self.suites[i]
            imu = suite.imu(R_WB, f_W[i], w_B, p_W[i, 2])
            p_i, v_i = p_W[i], v_W[i]
            fix = suite.gps(p_i, v_i) if gps else None
            obstacles = ([(m, obs[m, :3].copy()) for m in range(obs.shape[0])
                          if d_obs[i, m] < self.obstacle_range] if world else [])
            out.append(VehicleSample(t_usec, imu, fix, leader, obstacles, p_i, v_i, Theta,
                                     w_B, a_W[i]))
        return out

    def record(self) -> None:
        """Log the ground truth of the current sample when it falls on the telemetry grid."""
        if self.k % self.cfg.log_every != 0 or self.n_recorded >= self.n_log:
            return
        self.make_room()
        j = self.n_logged
        st = self.state
        d_W, tau_d = self._disturbance_now()
        u_app, T_app, tauB_app = self.kern.applied_wrench(st, self.plant)
        lg = self.log
        lg["t"][j] = self.t
        lg["p_W"][j] = st.p_W
        lg["v_W"][j] = st.v_W
        lg["Theta"][j] = st.Theta
        lg["omega"][j] = st.omega
        lg["d_W"][j] = d_W
        lg["tau_d"][j] = tau_d
        lg["p_t"][j] = self.traj.p_t[self.k]
        lg["v_t"][j] = self.traj.v_t[self.k]
        lg["p_o"][j] = self.traj.obs[self.k, :, :3]
        lg["u_applied_W"][j] = u_app
        lg["thrust"][j] = T_app
        lg["tau_applied_B"][j] = tauB_app
        self.n_recorded += 1
        self.row_logged()

    def step(self, omega_cmd: np.ndarray) -> bool:
        """Integrate every plant from ``t_k`` to ``t_{k+1}`` with ``omega_cmd`` (N, 4) held.

        Returns False (and does not advance) when the state is no longer finite.
        """
        if not np.isfinite(omega_cmd).all():
            return False
        s = self.cfg.substeps
        # the period's RK4 steps in one compiled call
        state = self.kern.plant_substeps(self.state, omega_cmd, self.traj.d_half,
                                         self.traj.taud_half, 2 * self.k * s, s, self.plant,
                                         self.dt / s, self._work)
        if not np.isfinite(state.p_W).all():
            return False
        if self.ground:
            v_before = state.v_W
            state = self._ground_contact(state)
            # touchdown: airborne at t_k, stopped by the ground during the step (a vehicle
            # already resting reads the reaction instead, _ground_reaction)
            landed = self.state.p_W[:, 2] > 0.0
            self._contact_dv_W = np.where(landed[:, None], state.v_W - v_before, 0.0)
        self.state = state
        self.k += 1
        return True

    @staticmethod
    def _ground_reaction(state, f_W, g):
        """Specific force with the ground's reaction: a vehicle resting on the ground plane
        (z <= 0) whose thrust and disturbance do not lift it (vertical ``f_W`` below g) is held
        at rest by the contact (``_ground_contact``), so it measures ``+g`` up, not free fall.
        Only in contact: airborne vehicles and lifting-off ones keep ``(u + d) / m``."""
        held = (state.p_W[:, 2] <= 0.0) & (f_W[:, 2] < g)
        if not held.any():
            return f_W
        f_W = f_W.copy()
        f_W[held] = (0.0, 0.0, g)
        return f_W

    @staticmethod
    def _ground_contact(state):
        """A vehicle below z = 0 rests on the ground: z = 0, at rest, level (keeps its yaw)."""
        below = state.p_W[:, 2] < 0.0
        if not below.any():
            return state
        p, v = state.p_W.copy(), state.v_W.copy()
        Th, Thd = state.Theta.copy(), state.Theta_dot.copy()
        p[below, 2] = 0.0
        v[below] = 0.0
        Th[below, 0:2] = 0.0
        Thd[below] = 0.0
        return state._replace(p_W=p, v_W=v, Theta=Th, Theta_dot=Thd)

    def truth_log(self) -> dict[str, np.ndarray]:
        """The recorded ground truth, trimmed to the samples logged so far."""
        return {k: v[: self.n_logged].copy() for k, v in self.log.items()}
