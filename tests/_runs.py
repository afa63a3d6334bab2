"""Run files shared by the tests that drive ``mole-jax calibrate`` end to end."""

#: A 2 s open-loop push on the Moon (constant soil, damping 10 N s/m and N m s/rad) by
#: Tsit5: the cheapest run a calibration study can reference. ``{solver_extra}``: more
#: ``[solver]`` lines (e.g. a step budget).
OPEN_LOOP_RUN_TOML = """\
gravity = "moon"
[soil]
model = "constant"
k1 = 10.0
k2 = 5.0
[damping]
cx = 10.0
cy = 10.0
ctheta = 10.0
[drive]
thrust = 20.0
lateral = 0.05
torque = 0.02
duration = 2.0
[solver]
method = "tsit5"
{solver_extra}"""


def open_loop_run_toml(max_steps: int | None = None) -> str:
    """`OPEN_LOOP_RUN_TOML`, with a step budget where given."""
    extra = "" if max_steps is None else f"max_steps = {max_steps}\n"
    return OPEN_LOOP_RUN_TOML.format(solver_extra=extra)
