"""The bench's geared DC motor driving the steering fork through a PWM + DIR H-bridge.

Figures from the paper (section 5): 2.5 N m stall torque and 130 rpm no-load speed at 24 V. Assumed
(docs/plant.md): both are measured at the gearbox output shaft, and that shaft turns the steering fork
1:1, so motor output torque is steer torque and shaft speed is delta_dot.

Model, quasi-static (the armature current follows the voltage instantly):

    torque_Nm = k_v * V - b * omega,   k_v = stall / V_rated,   b = stall / omega_no_load

Why quasi-static: a motor of this size has an electrical time constant L/R of the order of 1 ms, far
below both the mechanical time constant of the fork ((I_steer + J_reflected) / b, about 0.45 s) and the
10 ms control period, so the current settles within a small fraction of one tick. Keeping it out keeps
the plant linear, which lets the loop use the exact zero-order-hold step (Bicycle.step_motor).

H-bridge (Cytron MD10C / MD13S style, PWM + DIR, sign-magnitude, low-side brake in the off phase): in
the off phase both motor terminals are shorted, so the terminal voltage is supply in the on phase and 0
in the off phase, and the current never has to commutate through the supply (no discontinuous-current
mode). With a 20 kHz PWM, whose 50 us period is far below L/R, the current ripple is small and the
motor sees the average voltage, duty * supply, linear in the duty.

Direction: DIR = 1 drives a positive voltage, which turns the steering to the right (positive delta,
Meijaard's convention); DIR = 0 drives it to the left.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

RPM_TO_RAD_S = 2 * math.pi / 60


@dataclass(frozen=True)
class DCMotor:
    """Geared DC motor + H-bridge. Torques at the gearbox output (= steering fork, 1:1)."""
    stall_torque_Nm: float = 2.5
    no_load_speed_rpm: float = 130.0
    rated_voltage_V: float = 24.0
    supply_V: float = 24.0
    # Inertia of the rotor and gears seen at the output shaft (J_rotor * N^2): an assumed 3e-6 kg m^2
    # rotor of a 37 mm motor behind a 30:1 gearbox. Added to the steer inertia by Bicycle.step_motor.
    reflected_inertia_kgm2: float = 3e-6 * 30 ** 2

    def __post_init__(self):
        for key in ("stall_torque_Nm", "no_load_speed_rpm", "rated_voltage_V", "supply_V"):
            val = getattr(self, key)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"DCMotor.{key} must be a positive number, got {val!r}")
        j = self.reflected_inertia_kgm2
        if not (isinstance(j, (int, float)) and math.isfinite(j) and j >= 0):
            raise ValueError(f"DCMotor.reflected_inertia_kgm2 must be >= 0, got {j!r}")

    @property
    def no_load_speed_rad_s(self) -> float:
        return self.no_load_speed_rpm * RPM_TO_RAD_S

    @property
    def torque_per_volt_NmV(self) -> float:
        """k_v: stall torque per volt (= K_t / R)."""
        return self.stall_torque_Nm / self.rated_voltage_V

    @property
    def damping_Nms(self) -> float:
        """b: back-EMF damping (= K_t K_e / R), the torque lost per rad/s of shaft speed."""
        return self.stall_torque_Nm / self.no_load_speed_rad_s

    @property
    def back_emf_V_s(self) -> float:
        """K_e = b / k_v: the back-EMF per rad/s (no load at rated voltage: K_e * omega0 = V_rated)."""
        return self.damping_Nms / self.torque_per_volt_NmV

    def voltage(self, duty: float, direction: int, supply_V: float | None = None) -> float:
        """Average motor voltage from the PWM duty in [0, 1] and the DIR level (1: positive, 0: negative)."""
        if not (isinstance(duty, (int, float)) and math.isfinite(duty)) or not 0.0 <= duty <= 1.0:
            raise ValueError(f"PWM duty must be in [0, 1], got {duty!r}")
        if direction not in (0, 1):
            raise ValueError(f"DIR level must be 0 or 1, got {direction!r}")
        supply = self.supply_V if supply_V is None else supply_V
        if not (isinstance(supply, (int, float)) and math.isfinite(supply) and supply >= 0):
            raise ValueError(f"supply voltage must be >= 0, got {supply!r}")
        return duty * supply * (1.0 if direction else -1.0)

    def torque(self, voltage_V: float, shaft_speed_rad_s: float) -> float:
        """Output torque (N m) at the given average voltage and shaft (= steer) speed."""
        return self.torque_per_volt_NmV * voltage_V - self.damping_Nms * shaft_speed_rad_s

    def free_speed_rad_s(self, voltage_V: float) -> float:
        """The speed at which the torque is zero."""
        return self.torque_per_volt_NmV * voltage_V / self.damping_Nms
