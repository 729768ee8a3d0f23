"""The calibrated model exported for the cell's programs and tools (docs/deployment.md,
"Export"): a URDF, the D-H table with its deltas (the paper's CSV columns), and the
TOML robot model uscald itself reads (config/robots/).

Pure text: no I/O (the callers write the files). Each is the calibrated model as the
controller's joints see it: the D-H deltas the run estimated, and the zero those joints
miss (the correction measured on + the identified offsets - the correction held:
compensation.CalibratedCell.zero_deg) folded into the joints' theta offsets, so that
the exported model at the controller's readings is where the calibrated model puts the
flange. The joints' sag under gravity (where the run estimated compliance) is not a
D-H quantity and is left out; each file says so.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from uscald.compensation import CalibratedCell
from uscald.kinematics import DHLink, RobotModel

FORMATS = ("urdf", "dh-csv", "toml")


def exported_model(cell: CalibratedCell) -> RobotModel:
    """The calibrated D-H table with the zero folded into the theta offsets (model
    angles, the nominal's convention and ranges)."""
    arm = cell.arm
    z = np.radians(cell.zero_deg)
    links = tuple(DHLink(lk.theta_offset_rad + float(z[i]), lk.d_mm, lk.a_mm, lk.alpha_rad)
                  for i, lk in enumerate(arm.links))
    return replace(arm, links=links, name=f"{cell.nominal.name}, calibrated")


def _r(v: float) -> str:
    """A float as the shortest text that reads back to the same double."""
    return repr(float(v) + 0.0)


def _header(cell: CalibratedCell, comment: str, run: str) -> list[str]:
    zero = ", ".join(f"{v:+.6f}" for v in cell.zero_deg)
    return [f"{comment} {cell.nominal.name}, calibrated by uscald (run {run}).",
            f"{comment} D-H deltas estimated by the run; the zero the controller's joints miss "
            f"with the correction held ({zero} deg, model angles)",
            f"{comment} folded into the joints' theta offsets. The joints' sag under gravity is "
            "not in it."]


def to_urdf(cell: CalibratedCell, run: str = "-") -> str:
    """A URDF whose joint variables are the controller's readings (rad): joint i turns
    about z by sign_i q_i, after a fixed Rz(theta offset + convention offset), then its
    link's fixed Tz(d) Tx(a) Rx(alpha) (a fixed joint to link_i, the D-H frame i)."""
    model = exported_model(cell)
    conv = model.convention
    lo, hi = conv.limits_to_controller(np.array(model.joint_min_deg),
                                       np.array(model.joint_max_deg))
    lines = ['<?xml version="1.0"?>', "<!--", *(h[3:] for h in _header(cell, "   ", run)),
             "Lengths in m, angles in rad (URDF); link_6 is the D-H flange frame.", "-->",
             f'<robot name="{cell.nominal.name.split(" (")[0].replace(" ", "_").lower()}'
             '_calibrated">', '  <link name="base_link"/>']
    parent = "base_link"
    for i, lk in enumerate(model.links):
        j = i + 1
        theta0 = lk.theta_offset_rad + math.radians(conv.offset_deg[i])
        sign = conv.sign[i]
        speed = math.radians(model.speed_max_deg_s[i])
        lines += [
            f'  <link name="link_{j}_rot"/>',
            f'  <joint name="joint_{j}" type="revolute">',
            f'    <parent link="{parent}"/>', f'    <child link="link_{j}_rot"/>',
            f'    <origin xyz="0 0 0" rpy="0 0 {_r(theta0)}"/>',
            f'    <axis xyz="0 0 {_r(sign)}"/>',
            f'    <limit lower="{_r(math.radians(lo[i]))}" upper="{_r(math.radians(hi[i]))}" '
            f'effort="1000" velocity="{_r(speed)}"/>',
            "  </joint>",
            f'  <link name="link_{j}"/>',
            f'  <joint name="link_{j}_dh" type="fixed">',
            f'    <parent link="link_{j}_rot"/>', f'    <child link="link_{j}"/>',
            f'    <origin xyz="{_r(lk.a_mm / 1000.0)} 0 {_r(lk.d_mm / 1000.0)}" '
            f'rpy="{_r(lk.alpha_rad)} 0 0"/>',
            "  </joint>"]
        parent = f"link_{j}"
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def to_dh_csv(cell: CalibratedCell, run: str = "-") -> str:
    """The paper's D-H CSV (config.load_dh_csv reads its first five columns: the
    calibrated table, model angles) with the nominal values and the deltas beside."""
    model = exported_model(cell)
    nom = cell.nominal.links
    z = cell.zero_deg
    rows = [",".join(("joint", "theta_offset_deg", "d_mm", "a_mm", "alpha_deg",
                      "nominal_theta_offset_deg", "nominal_d_mm", "nominal_a_mm",
                      "nominal_alpha_deg", "zero_deg", "d_delta_mm", "a_delta_mm",
                      "alpha_delta_deg"))]
    for i, (lk, n) in enumerate(zip(model.links, nom, strict=True)):
        rows.append(",".join([str(i + 1), _r(math.degrees(lk.theta_offset_rad)), _r(lk.d_mm),
                              _r(lk.a_mm), _r(math.degrees(lk.alpha_rad)),
                              _r(math.degrees(n.theta_offset_rad)), _r(n.d_mm), _r(n.a_mm),
                              _r(math.degrees(n.alpha_rad)), _r(z[i]), _r(lk.d_mm - n.d_mm),
                              _r(lk.a_mm - n.a_mm),
                              _r(math.degrees(lk.alpha_rad - n.alpha_rad))]))
    return "\n".join(rows) + "\n"


def to_toml(cell: CalibratedCell, run: str = "-") -> str:
    """The robot model as config/robots/ holds it (config.RobotConfig): the calibrated
    links, the nominal's convention, travel ranges, speeds, stiffness and masses."""
    model = exported_model(cell)
    conv = model.convention
    lo, hi = conv.limits_to_controller(np.array(model.joint_min_deg),
                                       np.array(model.joint_max_deg))

    def vec(v: object) -> str:
        return "[" + ", ".join(_r(float(x)) for x in v) + "]"  # type: ignore[attr-defined]

    out = [*_header(cell, "#", run),
           f'name = "{model.name}"']
    g = model.gravity
    if g is not None:
        out += [f"stiffness_nm_rad = {vec(g.stiffness_nm_rad)}",
                f"stiffness_tol = {_r(g.stiffness_tol)}"]
    for lk in model.links:
        out += ["", "[[links]]", f"theta_offset_deg = {_r(math.degrees(lk.theta_offset_rad))}",
                f"d_mm = {_r(lk.d_mm)}", f"a_mm = {_r(lk.a_mm)}",
                f"alpha_deg = {_r(math.degrees(lk.alpha_rad))}"]
    out += ["", "[convention]", "sign = [" + ", ".join(str(int(s)) for s in conv.sign) + "]",
            f"offset_deg = {vec(conv.offset_deg)}",
            "", "[limits]", f"min_deg = {vec(lo)}", f"max_deg = {vec(hi)}",
            f"speed_max_deg_s = {vec(model.speed_max_deg_s)}"]
    if g is not None:
        for m in g.masses:
            out += ["", "[[masses]]", f"link = {m.link}", f"mass_kg = {_r(m.mass_kg)}",
                    f"position_mm = {vec(m.position_mm)}"]
    return "\n".join(out) + "\n"


def export(cell: CalibratedCell, fmt: str, run: str = "-") -> str:
    if fmt not in FORMATS:
        raise ValueError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    return {"urdf": to_urdf, "dh-csv": to_dh_csv, "toml": to_toml}[fmt](cell, run)
