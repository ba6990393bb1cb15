"""The tetherball scene: parameters, the generated MJCF and the kinematics shared by the env.

World frame: the pole's axis is the z axis (floor at z = 0). The robot stands on the +x axis and
plays counter-clockwise seen from above (the *robot's direction*: increasing azimuth
``atan2(y, x)``); the opponent plays clockwise. The robot's half is ``|azimuth| < pi / 2``.

The rope is a chain of ``n_links`` nested capsules, each on two hinges (local x, then local y),
the first anchored on the pole's surface near its top; the ball is welded to the end of the last
link. Rope links collide with the pole only (``contype=2, conaffinity=0``; the pole has
``contype=1, conaffinity=3``), so the rope winds around the pole and its free length shortens.

The arm has four position-controlled hinges, all ``gravcomp="1"``:

====  =========  =====================================================================
 #    joint      axis (positive direction)
====  =========  =====================================================================
 0    yaw        -z at the base: swings the paddle towards +y (the robot's direction)
 1    shoulder   +y: raises the upper arm
 2    elbow      +y: raises the forearm
 3    wrist      -z of the forearm: turns the paddle face, flicking it towards +y
====  =========  =====================================================================

At zero joint angles the arm points from its base towards the pole (-x). The paddle is a box
with its thin side along the wrist frame's y axis: its face normal points in the direction of
the swing. Of the arm only the paddle collides (with the ball and the pole); the base and the
links are visual, and the arm cannot reach the pole. The floor is visual too (the ball never
reaches it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np

__all__ = ["TetherballParams", "TetherballModel", "build_xml"]

ARM_JOINTS = ("yaw", "shoulder", "elbow", "wrist")


@dataclass(frozen=True)
class TetherballParams:
    """Every constant of the tetherball game. Lengths in m, angles in rad, masses in kg, s."""

    # --- simulation --------------------------------------------------------------------
    timestep: float = 0.002  # MuJoCo step (docs/method.md, "Tetherball": 0.004 was unstable)
    horizon: float = 2.0  # time limit of one turn
    chunk_time: float = 0.2  # turns are simulated in chunks; decided turns stop early
    integrator: str = "implicitfast"  # handles the servos' and the rope's damping implicitly
    # --- pole --------------------------------------------------------------------------
    pole_radius: float = 0.05  # a wide pole: one turn takes ~0.4 m of rope
    pole_height: float = 2.0  # standing on the floor (z = 0)
    # --- rope and ball -----------------------------------------------------------------
    n_links: int = 16  # capsules in the chain, two hinges each (docs/method.md "Tetherball")
    rope_length: float = 1.2  # anchor to the ball's attachment point
    link_radius: float = 0.006  # capsule radius of a rope link (docs/method.md, "Tetherball")
    link_mass: float = 0.004  # per link (docs/method.md, "Tetherball")
    rope_damping: float = 0.002  # per hinge, N m s / rad
    rope_armature: float = 1e-4  # per hinge (1e-5 went unstable, docs/method.md, "Tetherball")
    anchor_height: float = 1.9  # height of the rope's anchor on the pole's surface
    anchor_azimuth: float = math.pi  # where on the pole's circumference the anchor sits
    wound_pitch: float = 0.004  # height lost per wound link (keeps the turns apart)
    ball_radius: float = 0.09  # welded to the end of the last link
    ball_mass: float = 0.2
    # paddle-ball contact (MuJoCo solref: time constant, damping ratio): a spring-damper of
    # natural frequency 1 / (0.95 * 0.014 * 0.25) ~ 300 rad/s (the hit lasts ~5 steps, so that a
    # step's penetration stays small) and damping ratio 0.25 (restitution ~ 0.44)
    contact_solref: tuple[float, float] = (0.014, 0.25)
    contact_friction: float = 0.3  # sliding friction of ball, paddle and pole
    # --- arm ---------------------------------------------------------------------------
    base_position: tuple[float, float, float] = (1.5, 0.0, 1.1)  # yaw axis at this point
    shoulder_height: float = 0.08  # shoulder above the yaw joint
    upper_arm_length: float = 0.4  # shoulder to elbow
    forearm_length: float = 0.45  # elbow to wrist
    arm_radius: float = 0.03  # capsules of upper arm and forearm (visual only)
    upper_arm_mass: float = 1.0  # (all arm bodies are gravity-compensated)
    forearm_mass: float = 0.6
    paddle_size: tuple[float, float, float] = (0.24, 0.024, 0.2)  # length, thickness, height
    paddle_offset: float = 0.02  # gap between the wrist and the paddle's near edge
    paddle_mass: float = 0.3
    # joint limits = servo target ranges (yaw, shoulder, elbow, wrist)
    joint_range: tuple[tuple[float, float], ...] = (
        (-1.6, 1.6),  # yaw
        (-0.8, 1.6),  # shoulder
        (-2.6, 1.2),  # elbow
        (-1.4, 1.4),  # wrist
    )
    joint_armature: tuple[float, float, float, float] = (0.05, 0.05, 0.03, 0.02)  # kg m^2
    joint_damping: tuple[float, float, float, float] = (1.0, 1.0, 0.5, 0.1)  # N m s / rad
    servo_kp: tuple[float, float, float, float] = (600.0, 600.0, 300.0, 60.0)  # N m / rad
    servo_kv: tuple[float, float, float, float] = (30.0, 30.0, 12.0, 1.5)  # N m s / rad
    servo_force: tuple[float, float, float, float] = (150.0, 150.0, 80.0, 20.0)  # |torque| max
    # ready posture: the paddle folded back near the base, out of the ball's path
    home_qpos: tuple[float, float, float, float] = (-0.4, 1.0, -2.5, 0.0)
    # --- DMP: joint targets of one turn (rwdr.envs.tetherball.dmp) -----------------------------
    n_basis: int = 6  # basis functions per joint: 4 x 6 = 24 action parameters
    dmp_execution_time: float = 1.2  # the DMP's duration; targets are held afterwards
    dmp_dt: float = 0.01  # DMP grid; an integer multiple of ``timestep``
    # goal of the DMP = start joint positions + this offset (0: back to the ready posture)
    goal_offset: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    # action box |DMP weight| <= max_weight (clipped): a numerical guard, not a physical limit
    # (imitated swings reach ~8e4 on the last basis functions, where the phase is ~0.01)
    max_weight: float = 2e5
    # --- starting state (the ball after the opponent's hit) --------------------------------
    start_azimuth: tuple[float, float] = (1.75, 2.6)  # ball azimuth, the opponent's half
    start_polar: tuple[float, float] = (0.45, 1.0)  # free rope's angle from the vertical
    # ... and the ball's horizontal distance from the pivot (the arm's reach)
    start_radius: tuple[float, float] = (0.65, 0.95)
    max_wound_links: int = 5  # links of rope wound on the pole at the start, at most
    # window of the ball's azimuth seen from the pivot, relative to the pivot's azimuth, in the
    # winding direction: the free rope leaves the pole between radially and tangentially
    departure_window: tuple[float, float] = (0.2, 1.45)
    speed_factor: tuple[float, float] = (0.9, 1.15)  # x speed of a steady conical orbit
    vertical_speed: float = 0.3  # ball's vertical speed ~ U(-this, this)
    start_qpos_noise: float = 0.1  # arm start = home_qpos + U(-this, this) per joint
    velocity_noise: float = 0.02  # std of the estimated ball velocity's error (m/s)
    # --- rewards ---------------------------------------------------------------------------
    return_window: float = 0.5  # the turn ends this long after the first hit
    # returned: after the hit the ball gets at least this far around the pole (azimuth; pi / 2
    # is the border of the opponent's half) within ``return_window``
    return_azimuth: float = 0.5 * math.pi
    w_wind: float = 1.0  # per pi rad of winding progress after the hit
    max_progress: float = 2.0  # winding progress clipped to [-max_progress, max_progress] pi
    w_hit: float = 1.0  # bonus when the paddle touched the ball
    w_miss: float = 1.0  # penalty when it did not
    w_miss_distance: float = 2.0  # and per metre of the closest paddle-ball distance
    w_acc: float = 1e-5  # per (rad/s^2)^2 of mean squared commanded joint acceleration
    w_pole: float = 1.0  # penalty when the ball or the paddle touched the pole
    # reward of a numerically unstable turn (flagged in info); None: NaN, so that it cannot
    # be used silently
    unstable_reward: float | None = None

    def __post_init__(self) -> None:
        ratio = self.dmp_dt / self.timestep
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(
                f"dmp_dt must be an integer multiple of timestep, got {self.dmp_dt} and "
                f"{self.timestep}"
            )
        if self.n_links < 2:
            raise ValueError(f"n_links must be >= 2, got {self.n_links}")
        if not 0 <= self.max_wound_links < self.n_links - 1:
            raise ValueError("max_wound_links must be in [0, n_links - 1)")
        if self.dmp_execution_time > self.horizon:
            raise ValueError("dmp_execution_time must not exceed the horizon")

    @classmethod
    def from_kwargs(cls, **kwargs) -> TetherballParams:
        """Params from keyword arguments; unknown names raise ``TypeError``; lists -> tuples."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - names)
        if unknown:
            raise TypeError(f"unknown TetherballParams fields: {unknown}")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        return cls(**{k: tup(v) for k, v in kwargs.items()})

    # --- derived geometry -------------------------------------------------------------------
    @property
    def link_length(self) -> float:
        return self.rope_length / self.n_links

    @property
    def wrap_radius(self) -> float:
        """Distance from the axis of a link's centre line when it lies on the pole."""
        return self.pole_radius + self.link_radius + 0.0005

    @property
    def vertex_radius(self) -> float:
        """Distance from the axis of the joints of links wound on the pole (tangent polygon)."""
        half = 0.5 * self._wound_chord
        return math.hypot(self.wrap_radius, half)

    @property
    def wound_step(self) -> float:
        """Azimuth between successive joints of the wound rope."""
        return 2.0 * math.atan2(0.5 * self._wound_chord, self.wrap_radius)

    @property
    def _wound_chord(self) -> float:
        return math.sqrt(self.link_length**2 - self.wound_pitch**2)

    @property
    def frame_skip(self) -> int:
        return round(self.dmp_dt / self.timestep)

    @property
    def n_sim_steps(self) -> int:
        return round(self.horizon / self.timestep)


def _f(*values) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _look_at(eye, target) -> str:
    """MJCF camera ``pos`` and ``xyaxes`` looking from ``eye`` at ``target`` (z up)."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    forward = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(forward, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, forward)
    return f'pos="{_f(*eye)}" xyaxes="{_f(*x, *y)}"'


def build_xml(p: TetherballParams) -> str:
    """The MJCF of the scene (angles in radians)."""
    ll, r_link = p.link_length, p.link_radius
    ax, ay = (
        p.vertex_radius * math.cos(p.anchor_azimuth),
        p.vertex_radius * math.sin(p.anchor_azimuth),
    )
    solref = _f(*p.contact_solref)
    fr = _f(p.contact_friction, 0.005, 0.0001)

    rope_open, rope_close = [], []
    for i in range(p.n_links):
        pos = _f(ax, ay, p.anchor_height) if i == 0 else _f(0, 0, -ll)
        rope_open.append(
            f'<body name="link{i}" pos="{pos}">'
            f'<joint name="rope{i}x" axis="1 0 0" class="rope"/>'
            f'<joint name="rope{i}y" axis="0 1 0" class="rope"/>'
            f'<geom name="link{i}" class="rope" fromto="0 0 0 0 0 {-ll:.9g}"/>'
            f'<site name="link{i}_end" pos="0 0 {-ll:.9g}" size="0.001"/>'
        )
        rope_close.append("</body>")
    ball = (
        f'<body name="ball" pos="0 0 {-ll:.9g}">'
        f'<geom name="ball" type="sphere" size="{p.ball_radius}" pos="0 0 {-p.ball_radius:.9g}" '
        f'mass="{p.ball_mass}" rgba="0.95 0.85 0.1 1" contype="1" conaffinity="1" '
        f'solref="{solref}" friction="{fr}" condim="3"/>'
        f'<site name="ball" pos="0 0 {-p.ball_radius:.9g}" size="0.005"/>'
        "</body>"
    )
    rope = "".join(rope_open) + ball + "".join(reversed(rope_close))

    bx, by, bz = p.base_position
    L1, L2 = p.upper_arm_length, p.forearm_length
    pl, pt, ph = p.paddle_size
    paddle_x = -(p.paddle_offset + 0.5 * pl)
    joints_xml = []
    axes = ("0 0 -1", "0 1 0", "0 1 0", "0 0 -1")
    for j, name in enumerate(ARM_JOINTS):
        lo, hi = p.joint_range[j]
        joints_xml.append(
            f'<joint name="{name}" axis="{axes[j]}" range="{_f(lo, hi)}" '
            f'armature="{p.joint_armature[j]}" damping="{p.joint_damping[j]}"/>'
        )
    actuators = "".join(
        f'<position name="{name}" joint="{name}" kp="{p.servo_kp[j]}" kv="{p.servo_kv[j]}" '
        f'ctrlrange="{_f(*p.joint_range[j])}" '
        f'forcerange="{_f(-p.servo_force[j], p.servo_force[j])}"/>'
        for j, name in enumerate(ARM_JOINTS)
    )
    arm = (
        f'<body name="base" pos="{_f(bx, by, bz)}">'
        f'<geom type="cylinder" fromto="0 0 {-bz:.9g} 0 0 -0.05" size="0.08" class="visual" '
        'rgba="0.3 0.3 0.35 1"/>'
        '<body name="yaw_link" gravcomp="1">'
        f"{joints_xml[0]}"
        f'<geom type="cylinder" fromto="0 0 -0.05 0 0 {p.shoulder_height:.9g}" size="0.05" '
        'class="visual" mass="0.5" rgba="0.4 0.4 0.45 1"/>'
        f'<body name="upper_arm" pos="0 0 {p.shoulder_height:.9g}" gravcomp="1">'
        f"{joints_xml[1]}"
        f'<geom type="capsule" fromto="0 0 0 {-L1:.9g} 0 0" size="{p.arm_radius}" class="visual" '
        f'mass="{p.upper_arm_mass}" rgba="0.8 0.4 0.1 1"/>'
        f'<body name="forearm" pos="{-L1:.9g} 0 0" gravcomp="1">'
        f"{joints_xml[2]}"
        f'<geom type="capsule" fromto="0 0 0 {-L2:.9g} 0 0" size="{0.8 * p.arm_radius:.9g}" '
        f'class="visual" mass="{p.forearm_mass}" rgba="0.8 0.4 0.1 1"/>'
        f'<body name="paddle" pos="{-L2:.9g} 0 0" gravcomp="1">'
        f"{joints_xml[3]}"
        f'<geom name="paddle" type="box" pos="{paddle_x:.9g} 0 0" '
        f'size="{_f(pl / 2, pt / 2, ph / 2)}" mass="{p.paddle_mass}" rgba="0.15 0.3 0.8 1" '
        f'contype="1" conaffinity="1" solref="{solref}" friction="{fr}" condim="3"/>'
        f'<site name="paddle" pos="{paddle_x:.9g} 0 0" size="0.005"/>'
        "</body></body></body></body></body>"
    )

    cutoff = 2.0
    return f"""<mujoco model="tetherball">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{p.timestep}" integrator="{p.integrator}" gravity="0 0 -9.81"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/></visual>
  <default>
    <default class="rope">
      <joint type="hinge" damping="{p.rope_damping}" armature="{p.rope_armature}"/>
      <geom type="capsule" size="{r_link}" mass="{p.link_mass}" contype="2" conaffinity="0"
            rgba="0.9 0.9 0.9 1"/>
    </default>
    <default class="visual"><geom contype="0" conaffinity="0"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" width="512" height="512"
             rgb1="0.55 0.6 0.55" rgb2="0.5 0.55 0.5"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.95 1"
             width="256" height="256"/>
  </asset>
  <worldbody>
    <light pos="0.5 -1 4" dir="-0.1 0.25 -1" diffuse="0.8 0.8 0.8"/>
    <light pos="2 -3 3" dir="-0.4 0.6 -0.5" diffuse="0.4 0.4 0.4" castshadow="false"/>
    <camera name="side" {_look_at((1.6, -2.3, 1.9), (0.55, 0.0, 1.15))} fovy="50"/>
    <camera name="wide" {_look_at((3.2, -3.4, 2.6), (0.3, 0.0, 1.0))} fovy="45"/>
    <camera name="top" pos="0.4 0 5.5" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <geom name="floor" type="plane" size="4 4 0.1" material="grid" class="visual"/>
    <geom name="pole" type="cylinder" fromto="0 0 0 0 0 {p.pole_height}" size="{p.pole_radius}"
          contype="1" conaffinity="3" rgba="0.6 0.6 0.6 1" friction="{fr}"/>
    {rope}
    {arm}
  </worldbody>
  <actuator>{actuators}</actuator>
  <sensor>
    <framepos name="ball_pos" objtype="site" objname="ball"/>
    <framelinvel name="ball_vel" objtype="site" objname="ball"/>
    <framepos name="paddle_pos" objtype="site" objname="paddle"/>
    <distance name="paddle_ball" geom1="paddle" geom2="ball" cutoff="{cutoff}"/>
    <distance name="paddle_pole" geom1="paddle" geom2="pole" cutoff="{cutoff}"/>
    <distance name="ball_pole" geom1="ball" geom2="pole" cutoff="{cutoff}"/>
  </sensor>
</mujoco>
"""


class TetherballModel:
    """The compiled model with the addresses the simulator needs."""

    def __init__(self, params: TetherballParams | None = None) -> None:
        self.params = p = params or TetherballParams()
        self.xml = build_xml(p)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        m = self.model
        self.arm_qpos = np.array([m.jnt_qposadr[m.joint(n).id] for n in ARM_JOINTS])
        self.arm_dof = np.array([m.jnt_dofadr[m.joint(n).id] for n in ARM_JOINTS])
        self.rope_qpos = np.array(
            [m.jnt_qposadr[m.joint(f"rope{i}{a}").id] for i in range(p.n_links) for a in "xy"]
        )
        self.rope_dof = np.array(
            [m.jnt_dofadr[m.joint(f"rope{i}{a}").id] for i in range(p.n_links) for a in "xy"]
        )
        self.link_body = np.array([m.body(f"link{i}").id for i in range(p.n_links)])
        self.link_end_site = np.array([m.site(f"link{i}_end").id for i in range(p.n_links)])
        self.ball_site = m.site("ball").id
        self.paddle_body = m.body("paddle").id
        self.paddle_site = m.site("paddle").id

        def sensor_slice(name):
            s = m.sensor(name)
            return slice(int(s.adr[0]), int(s.adr[0] + s.dim[0]))

        self.sensor = {
            name: sensor_slice(name)
            for name in (
                "ball_pos",
                "ball_vel",
                "paddle_pos",
                "paddle_ball",
                "paddle_pole",
                "ball_pole",
            )
        }
        self.nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        self.anchor = np.array(
            [
                p.vertex_radius * math.cos(p.anchor_azimuth),
                p.vertex_radius * math.sin(p.anchor_azimuth),
                p.anchor_height,
            ]
        )

    def rope_points(self, data: mujoco.MjData) -> np.ndarray:
        """[n_links + 1, 3]: the anchor and the end of every link (after kinematics)."""
        return np.concatenate([self.anchor[None], data.site_xpos[self.link_end_site]], axis=0)

    def pivot_index(self, points: np.ndarray, tol: float = 0.01) -> int:
        """Index into :meth:`rope_points` of the point where the rope leaves the pole.

        Walking from the anchor, the last rope point of the unbroken run of points that lie on
        the pole (within ``tol`` of the wound joints' radius).
        """
        radial = np.linalg.norm(points[:, :2], axis=1)
        on_pole = radial <= self.params.vertex_radius + tol
        off = np.flatnonzero(~on_pole)
        return int(len(points) - 1 if off.size == 0 else max(off[0] - 1, 0))
