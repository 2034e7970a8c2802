"""Ground-truth physics of one guided walk, integrated at ``sim.physics_hz`` (docs/simulator.md).

Three coupled systems are stepped together with explicit Euler:

* **Robot**: a pure-pursuit follower over random waypoints inside the room issues
  ``(v, omega)`` commands at ``cmd_hz`` (minimum turning radius, slower in curves, cruise
  speed changing at waypoints, occasional stops); each wheel follows its command through a
  first-order lag with slip noise, and the pose integrates the actual wheel speeds. The
  walls bound it (:mod:`hapticguide.sim.room`): a waypoint whose turn cannot be completed
  inside the room is not chosen, and a command that would leave the robot no escape
  circle is replaced by a turn onto the one it has, slowing toward that turn's speed.
* **Haptic device**: the end effector follows the person's hand inside a circular workspace
  and renders ``F = -k r - b dr/dt``. Past the workspace edge the handle stops and the arm
  flexes (felt as a soft arm spring); past the arm's slack the arm moves the body.
* **Person**: a unicycle that only feels the force, through a reaction delay and with an
  anticipation that extrapolates the felt force by its rate of change. Pace: a correction
  with a time constant below a second toward a habitual speed that itself adapts to the
  walked speed, plus a delayed force gain. A pace that reacted to the spring with its full
  stiffness through the delay would oscillate; real people do not. Heading: turn toward
  where the felt lateral pull says the handle is, plus an internal model that keeps turning
  as the guide keeps turning (integral action), limited in turn rate. What the person
  intends and no sensor shows (drifting pace and turn preferences, hesitations at turn
  onsets and stops, over- and under-turning) comes from :mod:`hapticguide.sim.intent`.
  The torso moves sideways over discrete foot placements (:mod:`hapticguide.sim.gait`, a
  linear inverted pendulum with step-to-step variation); torso yaw oscillation at stride
  frequency and forward lean are added to give the torso pose that motion capture sees.
  The walls stop the person as a body (a disc of :data:`BODY_RADIUS_M` times the body
  scale): at a contact they are held at the wall and their pace drops to zero, a bump,
  and the arm's pull cannot drag them through.

Simulating at 200 Hz and sampling the sensors from it means that a 4 Hz tick grid aliases the
~0.6 Hz sway and the step rhythm the way a real recording does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hapticguide.config import SimParams
from hapticguide.sim.gait import SteppingGait
from hapticguide.sim.intent import Intent, PersonNoise
from hapticguide.sim.participants import Participant
from hapticguide.sim.room import WallGuard, turn_clear

ARM_STIFFNESS_N_M = 300.0  # felt stiffness of the arm once the handle is at its stop
ARM_SLACK_M = 0.12  # how far the arm can flex/extend before it moves the body
FORCE_FILTER_S = 0.1  # proprioceptive smoothing of the felt force
TURN_LAG_S = 0.1  # body inertia between the wanted and the actual turn rate
TURN_INTEGRAL_S = 1.5  # how fast a person adopts the guide's ongoing turn
HANDLE_Z_M = 0.85  # height of the haptic handle
MIN_SEPARATION_M = 0.45  # robot centre to torso centre: robot half-length + torso depth
BODY_RADIUS_M = 0.25  # the person against a wall, x body scale: the torso's half-width with
#: the arm beside it (0.18 + 0.045 in the depth model's body), and the sway off the path


@dataclass
class Truth:
    """Physics-rate ground truth of one session; arrays share the time axis ``t`` (s)."""

    t: np.ndarray  # (N,)
    robot: np.ndarray  # (N, 3) x, y, yaw of the robot centre
    wheels: np.ndarray  # (N, 2) actual left/right wheel speeds, m/s
    walk: np.ndarray  # (N, 3) person's walking path (centre of mass, walking heading)
    torso: np.ndarray  # (N, 3) torso marker pose: walk + sway + lean, yaw + oscillation
    lean: np.ndarray  # (N,) forward lean of the upper body, m
    r: np.ndarray  # (N, 2) end effector in the device frame (= robot frame axes), m
    r_dot: np.ndarray  # (N, 2) its velocity as the device estimates it, m/s
    force: np.ndarray  # (N, 2) force the device renders on the hand, device frame, N
    hand: np.ndarray  # (N, 3) hand position in the world (on the handle), m
    shoulder: np.ndarray  # (N, 3) shoulder of the holding arm in the world, m
    feet: np.ndarray  # (N, 2, 3) left and right ankle in the world (z: lift), m
    hesitating: np.ndarray  # (N,) bool: the person hesitates (intent, not sensed)
    wall_contact: np.ndarray  # (N,) bool: a wall holds the person's body at this pose
    guarded: np.ndarray  # (N,) bool: the robot follows the wall guard's escape turn
    cmd_t: np.ndarray  # (M,) command times, s
    cmd: np.ndarray  # (M, 2) commanded linear (m/s) and angular (rad/s) velocity


class _Waypoints:
    """Lazily drawn random waypoints that stay inside the room's margins."""

    def __init__(self, rng: np.random.Generator, params: SimParams, start: tuple[float, float],
                 turn_radius_m: float):
        self.rng = rng
        self.room_m = params.room_m
        self.turn_radius_m = turn_radius_m
        self.clear_m = params.robot.footprint_radius_m + params.robot.wall_buffer_m
        self.lo = params.robot.wall_margin_m
        self.hi = params.room_m - params.robot.wall_margin_m
        self.spacing = params.robot.waypoint_spacing_m
        self.turn_std_deg = params.robot.waypoint_turn_std_deg
        self.points = [start]
        self.heading = float(rng.uniform(-math.pi, math.pi))
        for _ in range(2):
            self._extend()

    def _extend(self) -> None:
        """Next waypoint: a random turn and distance, redrawn until it lies inside the room's
        margins and the turn onto it, at the robot's widest turning radius, keeps the
        footprint inside the room (:func:`hapticguide.sim.room.turn_clear`; not for the
        first waypoint, which the robot starts facing).

        Among rejected draws the one closest to the room centre, clipped into the margins,
        is kept as a fallback, so a guide boxed into a corner turns away smoothly instead
        of spinning in place (the wall guard makes the turn it can).
        """
        x0, y0 = self.points[-1]
        first = len(self.points) == 1
        c = (self.lo + self.hi) / 2
        best, best_d = None, math.inf
        for _ in range(50):
            turn = float(np.clip(self.rng.normal(0.0, math.radians(self.turn_std_deg)), -2, 2))
            dist = self.rng.uniform(*self.spacing)
            h = self.heading + turn
            x, y = x0 + dist * math.cos(h), y0 + dist * math.sin(h)
            if (self.lo <= x <= self.hi and self.lo <= y <= self.hi
                    and (first or turn_clear(x0, y0, self.heading, turn, self.turn_radius_m,
                                             self.clear_m, self.room_m))):
                best = (x, y, h)
                break
            d = math.hypot(x - c, y - c)
            if d < best_d:
                best, best_d = (x, y, h), d
        x, y, self.heading = best
        self.points.append((_clip(x, self.lo, self.hi), _clip(y, self.lo, self.hi)))

    def get(self, i: int) -> tuple[float, float]:
        while len(self.points) <= i:
            self._extend()
        return self.points[i]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


def _held_by_walls(x: float, y: float, radius: float, room_m: float
                   ) -> tuple[float, float, bool]:
    """A body's centre held ``radius`` inside the walls, and whether a wall held it."""
    hx, hy = _clip(x, radius, room_m - radius), _clip(y, radius, room_m - radius)
    return hx, hy, hx != x or hy != y


def body_radius(person: Participant) -> float:
    """The radius of ``person``'s body against a wall (:data:`BODY_RADIUS_M` times their
    body scale)."""
    return BODY_RADIUS_M * person.body_scale


def physics_steps(params: SimParams, duration_s: float) -> int:
    """Number of physics steps of a session of ``duration_s`` seconds."""
    return round(duration_s * params.physics_hz) + 1


def simulate_truth(
    params: SimParams, person: Participant, duration_s: float, rng: np.random.Generator,
    noise: PersonNoise,
) -> Truth:
    """Integrate one session of ``duration_s`` seconds for ``person``.

    ``rng`` drives the robot (path, speeds, stops, wheel slip) and ``noise`` every random
    choice of the person (at least :func:`physics_steps` rows): the two never share draws,
    so a person can be replayed with another future over the same robot path.
    """
    rp, hp = params.robot, params.haptic
    dt = 1.0 / params.physics_hz
    n = physics_steps(params, duration_s)
    if len(noise.normal) < n:
        raise ValueError(f"person noise has {len(noise.normal)} rows for {n} physics steps")
    cmd_every = max(1, round(params.physics_hz / params.sensors.cmd_hz))
    delay_steps = max(1, round(person.reaction_delay_s * params.physics_hz))
    half_wb = rp.wheel_base_m / 2

    # Robot starts inside the margins, heading to its first waypoint; the person stands
    # behind holding the handle at rest (r = 0).
    lo, hi = rp.wall_margin_m + 0.5, params.room_m - rp.wall_margin_m - 0.5
    start = (float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi)))
    guard = WallGuard(params.room_m, rp)
    # the tightest turn's speed, to which the guard slows the robot
    v_tight = min(rp.max_turn_rate_rad_s * rp.min_turn_radius_m,
                  math.sqrt(rp.max_lateral_accel_m_s2 * rp.min_turn_radius_m))
    wps = _Waypoints(rng, params, start, guard.radius(rp.speed_m_s[1]))
    wp_i = 1
    tx, ty = wps.get(wp_i)
    rx, ry = start
    ryaw = math.atan2(ty - ry, tx - rx)
    wl = wr = 0.0
    slip_l = slip_r = 0.0
    v_ref = 0.0  # follower's rate-limited speed
    seg_speed = float(rng.uniform(*rp.speed_m_s))
    stop_until = 1.0  # the guide waits one second before it starts
    cmd_v = cmd_w = 0.0
    guarding, guard_turn = False, 0.0  # the guard's escape turn, and how far it has turned

    a_f, a_l = person.arm_reach_m, person.hand_lateral_m
    ox = rx - rp.device_offset_m * math.cos(ryaw)
    oy = ry - rp.device_offset_m * math.sin(ryaw)
    hyaw = ryaw
    ch, sh = math.cos(hyaw), math.sin(hyaw)
    radius = body_radius(person)
    hx, hy, _ = _held_by_walls(ox - (a_f * ch - a_l * sh), oy - (a_f * sh + a_l * ch),
                               radius, params.room_m)
    v_h = 0.0
    v_hab = 0.0
    omega_h = 0.0
    intent = Intent(person, noise, dt)
    gait = SteppingGait(person, noise, hx, hy, hyaw)
    r_prev = (0.0, 0.0)
    turn_int = 0.0
    felt_x = felt_y = 0.0  # low-passed felt force (its derivative drives anticipation)
    hist = np.zeros((n + delay_steps, 4))  # delay line: filtered and raw felt force

    out = {k: np.zeros((n, 3)) for k in ("robot", "walk", "torso", "hand", "shoulder")}
    feet = np.zeros((n, 2, 3))
    hesitating = np.zeros(n, bool)
    contact, guarded = np.zeros(n, bool), np.zeros(n, bool)
    wheels, r_arr, rd_arr, f_arr = (np.zeros((n, 2)) for _ in range(4))
    lean_arr = np.zeros(n)
    cmd_t, cmd = [], []
    tau_slip = 0.5
    slip_sigma = rp.wheel_noise * math.sqrt(2 * dt / tau_slip)

    for i in range(n):
        t = i * dt
        # --- robot: follower at command rate --------------------------------------------
        if i % cmd_every == 0:
            dx, dy = tx - rx, ty - ry
            dist = math.hypot(dx, dy)
            # reached; or given up once the guard has turned the robot half a circle in all
            # since it took this waypoint (one it cannot reach from where the walls allow)
            if dist < rp.lookahead_m or guard_turn > math.pi:
                guard_turn = 0.0
                wp_i += 1
                tx, ty = wps.get(wp_i)
                seg_speed = float(np.clip(seg_speed + rng.normal(0, rp.speed_change_m_s),
                                          *rp.speed_m_s))
                if rng.random() < rp.stop_probability:
                    stop_until = t + float(rng.uniform(*rp.stop_duration_s))
                dx, dy = tx - rx, ty - ry
                dist = math.hypot(dx, dy)
            alpha = _wrap(math.atan2(dy, dx) - ryaw)
            # pure pursuit with a minimum turning radius: a guide never spins in place
            kappa = 2 * math.sin(alpha) / max(dist, rp.lookahead_m)
            kappa = _clip(kappa, -1 / rp.min_turn_radius_m, 1 / rp.min_turn_radius_m)
            v_goal = 0.0 if t < stop_until else seg_speed
            if abs(kappa) > 1e-6 and v_goal > 0:
                v_curve = math.sqrt(rp.max_lateral_accel_m_s2 / abs(kappa))
                v_goal = max(min(v_goal, v_curve, rp.max_turn_rate_rad_s / abs(kappa)), 0.1)
            if guarding:
                v_goal = min(v_goal, v_tight)
            step = rp.max_accel_m_s2 * dt * cmd_every
            v_ref = _clip(v_goal, v_ref - step, v_ref + step)
            cmd_v = v_ref
            cmd_w = _clip(v_ref * kappa, -rp.max_turn_rate_rad_s, rp.max_turn_rate_rad_s)
            escape = guard.check(rx, ry, ryaw, cmd_v, cmd_w)
            guarding = escape is not None
            if guarding:
                cmd_v, cmd_w = escape
                guard_turn += abs(cmd_w) * dt * cmd_every
            cmd_t.append(t)
            cmd.append((cmd_v, cmd_w))
        # wheels: first-order lag toward the command, multiplicative slip (OU noise)
        wl += (cmd_v - cmd_w * half_wb - wl) * dt / rp.wheel_lag_s
        wr += (cmd_v + cmd_w * half_wb - wr) * dt / rp.wheel_lag_s
        slip_l += -slip_l * dt / tau_slip + slip_sigma * rng.standard_normal()
        slip_r += -slip_r * dt / tau_slip + slip_sigma * rng.standard_normal()
        vl, vr = wl * (1 + slip_l), wr * (1 + slip_r)
        v_r, w_r = (vl + vr) / 2, (vr - vl) / rp.wheel_base_m
        cr, sr = math.cos(ryaw), math.sin(ryaw)
        ox = rx - rp.device_offset_m * cr
        oy = ry - rp.device_offset_m * sr

        # --- haptic device ----------------------------------------------------------------
        ch, sh = math.cos(hyaw), math.sin(hyaw)
        nat_x = hx + a_f * ch - a_l * sh
        nat_y = hy + a_f * sh + a_l * ch
        ex, ey = nat_x - ox, nat_y - oy
        fx_free, fy_free = cr * ex + sr * ey, -sr * ex + cr * ey  # device frame
        rad = math.hypot(fx_free, fy_free)
        scale = min(1.0, hp.workspace_radius_m / rad) if rad > 0 else 1.0
        r_x, r_y = fx_free * scale, fy_free * scale
        rdx, rdy = (r_x - r_prev[0]) / dt, (r_y - r_prev[1]) / dt
        r_prev = (r_x, r_y)
        fdx = -hp.stiffness_n_m * r_x - hp.damping_ns_m * rdx
        fdy = -hp.stiffness_n_m * r_y - hp.damping_ns_m * rdy
        # beyond the workspace the arm flexes: felt as a soft arm spring, and past its slack
        # the arm drags (or blocks) the body kinematically
        ax, ay = fx_free - r_x, fy_free - r_y
        tot_x = fdx - ARM_STIFFNESS_N_M * ax
        tot_y = fdy - ARM_STIFFNESS_N_M * ay
        fw_x, fw_y = cr * tot_x - sr * tot_y, sr * tot_x + cr * tot_y  # world
        felt_x += (fw_x - felt_x) * dt / FORCE_FILTER_S
        felt_y += (fw_y - felt_y) * dt / FORCE_FILTER_S
        hist[i + delay_steps] = (felt_x, felt_y, fw_x, fw_y)
        slack = math.hypot(ax, ay)
        if slack > ARM_SLACK_M:
            k = (slack - ARM_SLACK_M) / slack
            hx, hy, touch = _held_by_walls(hx - (cr * ax * k - sr * ay * k),
                                           hy - (sr * ax * k + cr * ay * k), radius,
                                           params.room_m)
            if touch:
                v_h, contact[i] = 0.0, True

        # --- person: reacts to the felt force after the reaction delay -------------------
        pf_x, pf_y, pw_x, pw_y = hist[i]
        dfx, dfy = (pw_x - pf_x) / FORCE_FILTER_S, (pw_y - pf_y) / FORCE_FILTER_S  # dF/dt
        ant = person.anticipation_s
        f_long = (pf_x + ant * dfx) * ch + (pf_y + ant * dfy) * sh
        f_lat = -(pf_x + ant * dfx) * sh + (pf_y + ant * dfy) * ch
        # bearing of the handle as the lateral pull tells it (small-angle lever: the arm)
        bearing = f_lat / (hp.stiffness_n_m * a_f)
        intent.step(i, t, bearing, f_long)
        v_hab += (v_h - v_hab) * dt / person.pace_adaptation_s
        v_goal_h = (v_hab + person.force_gain_m_s_per_n * f_long + intent.pace) \
            * intent.pace_factor(t)
        v_h += (v_goal_h - v_h) * dt / person.pace_time_constant_s
        v_h = _clip(v_h, 0.0, person.max_speed_m_s)
        turn_int += bearing * dt / TURN_INTEGRAL_S  # internal model: keep turning as the guide
        w_goal_h = person.heading_gain_per_s * intent.turn_gain * (bearing + turn_int) \
            + intent.turn
        w_goal_h = _clip(w_goal_h, -person.max_turn_rate_rad_s, person.max_turn_rate_rad_s)
        omega_h += (w_goal_h - omega_h) * dt / TURN_LAG_S
        f_long = pf_x * ch + pf_y * sh

        # stepping gait and lean on top of the walking path
        v_h = _clip(v_h + gait.update(i, dt, hx, hy, hyaw, v_h, omega_h), 0.0, person.max_speed_m_s)
        walking = _clip(v_h / 0.15, 0.0, 1.0)
        sway = gait.lat
        yaw_osc = person.yaw_osc_rad * walking * math.sin(gait.phase + 0.6)
        lean = _clip(person.lean_m_per_n * f_long, -0.02, 0.05)

        out["robot"][i] = (rx, ry, ryaw)
        out["walk"][i] = (hx, hy, hyaw)
        out["torso"][i] = (
            hx + lean * ch - sway * sh,
            hy + lean * sh + sway * ch,
            _wrap(hyaw + yaw_osc),
        )
        bs = person.body_scale
        out["hand"][i] = (ox + cr * r_x - sr * r_y, oy + sr * r_x + cr * r_y, HANDLE_Z_M)
        out["shoulder"][i] = (
            hx + lean * ch - (a_l * 0.9 + sway) * sh,
            hy + lean * sh + (a_l * 0.9 + sway) * ch,
            1.42 * bs,
        )
        feet[i] = gait.feet
        hesitating[i] = intent.pace_factor(t) < 1.0
        guarded[i] = guarding
        wheels[i] = (vl, vr)
        r_arr[i] = (r_x, r_y)
        rd_arr[i] = (rdx, rdy)
        f_arr[i] = (fdx, fdy)
        lean_arr[i] = lean

        # --- integrate --------------------------------------------------------------------
        rx += v_r * cr * dt
        ry += v_r * sr * dt
        ryaw = _wrap(ryaw + w_r * dt)
        hx += v_h * ch * dt
        hy += v_h * sh * dt
        hyaw = _wrap(hyaw + omega_h * dt)
        # bodies cannot overlap: a person never walks through the robot
        gx, gy = hx - rx, hy - ry
        gap = math.hypot(gx, gy)
        if gap < MIN_SEPARATION_M:
            hx = rx + gx / gap * MIN_SEPARATION_M
            hy = ry + gy / gap * MIN_SEPARATION_M
            v_h = 0.0
        # walls stop the body, last, so nothing (its walk, the robot) pushes it through
        hx, hy, touch = _held_by_walls(hx, hy, radius, params.room_m)
        if touch:  # the pose held is the next step's
            v_h = 0.0
            contact[min(i + 1, n - 1)] = True

    return Truth(
        t=np.arange(n) * dt,
        wheels=wheels,
        lean=lean_arr,
        feet=feet,
        hesitating=hesitating,
        wall_contact=contact,
        guarded=guarded,
        r=r_arr,
        r_dot=rd_arr,
        force=f_arr,
        cmd_t=np.asarray(cmd_t),
        cmd=np.asarray(cmd),
        **out,
    )
