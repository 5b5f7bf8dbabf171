"""The ``fesph`` command (also ``python -m fesph_fenicsx``) and what the demos share with
it: a quiet console, checked numbers with units, negative numbers that parse, the options of
a run and the exit status it ends with.

argparse reads ``--end-time -1e-6`` as two options ("expected one argument"), so
:func:`parse` joins an option and a negative number that follows it (``--end-time=-1e-6``)
before parsing; the option's type then says what is wrong with the value.
"""

from __future__ import annotations

import argparse
import logging
import math
import re
import signal
import sys
from pathlib import Path

#: Simulated times above this are refused by :func:`end_time`: impact runs last µs to ms,
#: so a larger value is a time meant in µs (``--end-time 150``).
MAX_END_TIME = 1.0e-2  # s

_NEGATIVE = re.compile(r"^-(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def quiet_console(comm, notice: bool = True) -> None:
    """Keep the console to the run's own output: FFCx, UFL and DOLFINx log warnings only,
    and the INFO lines of the C compiler runs (FFCx 0.5 compiles forms through cffi and
    distutils, which set the root logger to INFO: "INFO:root:running build_ext", some 40
    lines; FEniCS/ffcx#553) are dropped. With ``notice``, rank 0 says so when the kernels
    are not compiled yet (the first run after a change, without set-up's warm-up)."""
    for name in ("ffcx", "UFL", "ufl", "dolfinx"):
        logging.getLogger(name).setLevel(logging.WARNING)
    root = logging.getLogger()
    if _drop_build_info not in root.filters:
        root.addFilter(_drop_build_info)
    from .warmup import is_current

    if notice and comm.rank == 0 and not is_current():
        print("fesph_fenicsx: compiling kernels, once (about 2 min; set-up does it ahead: "
              "python -m fesph_fenicsx warm-up)", file=sys.stderr, flush=True)


def _drop_build_info(record: logging.LogRecord) -> bool:
    return record.levelno >= logging.WARNING or not any(
        part in record.pathname for part in ("distutils", "setuptools", "cffi"))


def parse(parser: argparse.ArgumentParser, argv=None) -> argparse.Namespace:
    """``parser.parse_args(argv)`` with negative numbers accepted as option values."""
    argv = list(sys.argv[1:] if argv is None else argv)
    joined = []
    for arg in argv:
        if (joined and joined[-1].startswith("--") and "=" not in joined[-1]
                and _NEGATIVE.match(arg)):
            joined[-1] = f"{joined[-1]}={arg}"
        else:
            joined.append(arg)
    return parser.parse_args(joined)


def positive(unit: str, integer: bool = False):
    """An argparse type: a finite number > 0 (an integer ≥ 1 with ``integer``), ``unit``
    named in the error."""

    def convert(text: str):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            kind = "an integer" if integer else "a number"
            raise argparse.ArgumentTypeError(f"expected {kind} ({unit}), got {text!r}")
        if not (value > 0 and math.isfinite(value)):
            raise argparse.ArgumentTypeError(f"must be > 0 ({unit}), got {text}")
        return value

    convert.__name__ = "positive integer" if integer else "positive number"
    return convert


def end_time(text: str) -> float:
    """An argparse type: a simulated end time in s, > 0 and at most :data:`MAX_END_TIME`."""
    value = positive("s")(text)
    if value > MAX_END_TIME:
        raise argparse.ArgumentTypeError(
            f"{text} s is longer than any impact run ({MAX_END_TIME:g} s at most here); "
            f"times are in s: {text} µs is {value * 1e-6:g}")
    return value


def exit_status(status: str, signum: int = 0) -> int:
    """The process exit code of a run that ended with ``status`` (Simulation.status, or
    "unstable"): 0 when it reached its end, 128 + the signal when interrupted (the shell's
    convention), 2 when stopped unstable, 3 at max_steps."""
    if status in ("end_time", "rest"):
        return 0
    if status == "interrupted":
        return 128 + (signum or signal.SIGINT)
    return {"unstable": 2, "max_steps": 3}.get(status, 1)


# -- the fesph command ----------------------------------------------------------------------------
#: The paper's cases by command-line name, and the case names of :mod:`~fesph_fenicsx.runs`.
CASES = {"taylor": None, "rod-plate": "plate", "half-space": "half_space"}

DESCRIPTION = """\
fesph_fenicsx: coupled FE-SPH explicit dynamics for high-velocity impact (Wang, Wang & Bian
2007) on FEniCSx. Units are SI throughout: m, s, m/s, kg, Pa.

commands:
  run TARGET ...   run a paper case (taylor, rod-plate, half-space), a scene file (SCENE.py,
                   defining scene(comm) -> fesph_fenicsx.Scene) or a gmsh mesh (MESH.geo or
                   MESH.msh with physical groups; its bodies from --body)
  materials        list the material presets (--body NAME=MATERIAL:VX,VY takes their names)
  warm-up          compile and cache every kernel (set-up does it)

Every run writes OUT/summary.json, history.csv, figures and a ParaView series
(fe.xdmf, particles.xdmf); the exit status is 0 when the run reached its end (end time
or rest), 2 when it stopped unstable, 3 at the step limit, 128 + N on signal N."""

EXAMPLES = """\
examples:
  fesph run taylor --method coupled --out out_taylor
  fesph run taylor --method sph --velocity 500 --end-time 60e-6
  fesph run rod-plate --method fe coupled --cell-size 1e-3
  fesph run half-space --velocity 8000 --times 5e-6 10e-6
  fesph run MESH.geo --body bar=steel:0,-300 --boundary axis=axis --wall 0,0:0,1
  mpirun -n 2 fesph run taylor --quiet"""


def run_parser(prog: str = "fesph run") -> argparse.ArgumentParser:
    """The options of ``fesph run`` (the demos take the same)."""
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION.split("\n\n")[0],
                                epilog=EXAMPLES,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", help="taylor | rod-plate | half-space | SCENE.py | MESH.geo | "
                   "MESH.msh")
    p.add_argument("--method", nargs="+", choices=["fe", "sph", "coupled"],
                   help="fe (erosion), sph or coupled (default: coupled; for the rod cases "
                   "the paper's methods, several allowed)")
    p.add_argument("--velocity", type=positive("m/s"), metavar="V",
                   help="impact speed, m/s (default: "
                   "the case's: taylor 221, rod-plate 1500, half-space 4000)")
    p.add_argument("--end-time", type=end_time, metavar="T",
                   help="simulated time to stop at, s (default: "
                   "taylor 150e-6 or at rest, rods their last figure time, meshes 50e-6)")
    p.add_argument("--resolution", metavar="N",
                   type=positive("refinement of 7 x 47 quads", integer=True),
                   help="taylor: refinement of the paper's 7 x 47 quads, 1 (default 1: 658 "
                   "triangles of 0.54 mm)")
    p.add_argument("--cell-size", type=positive("m"), metavar="H",
                   help="rods: cell (or particle) size, m (default: the paper's per "
                   "method); .geo meshes: the largest cell size, m (gmsh Mesh.MeshSizeMax)")
    p.add_argument("--cfl", type=positive("Courant number"), metavar="C", default=0.5,
                   help="Courant number, 1 (default 0.5)")
    p.add_argument("--out", metavar="DIR",
                   help="output folder (default: out_taylor_impact, out_rod_plate, "
                   "out_rod_half_space, out_<file name>)")
    p.add_argument("--paraview", type=int, metavar="N",
                   help="ParaView frames over the end time (0: "
                   "none; default 25, rods 10), plus t = 0 and the end of the run")
    p.add_argument("--paraview-every", type=end_time, metavar="DT",
                   help="s of simulated time between ParaView frames (instead of --paraview)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, summary or tables")
    p.add_argument("--checkpoint-every", type=end_time, metavar="DT",
                   help="s of simulated time between checkpoints (OUT/checkpoints/)")
    p.add_argument("--restart", type=Path, metavar="PATH", help="paper cases: continue the "
                   "run saved in this checkpoint (pass the scene's options again)")
    p.add_argument("--times", type=end_time, nargs="+", metavar="T",
                   help="rods: figure times, s (default: the paper's); the runs end at the last")
    p.add_argument("--sph-energy", choices=["pairwise", "constitutive"],
                   help="rods: Settings.sph_energy (default constitutive)")
    p.add_argument("--diagonal", choices=["alternate", "right"], help="taylor: how each "
                   "quad is split into two triangles (default alternate)")
    p.add_argument("--no-rest-stop", action="store_true",
                   help="taylor: run to --end-time even when the bar is at rest")
    p.add_argument("--particles-per-cell", action="store_true", help="taylor, method sph: "
                   "one particle per cell instead of the 10 x 63 lattice")
    p.add_argument("--body", action="append", type=body_option, metavar="NAME=MATERIAL:VX,VY",
                   help="meshes: the cell group NAME is a body of the preset MATERIAL "
                   "(fesph materials) with initial velocity VX,VY m/s (':VX,VY' optional)")
    p.add_argument("--boundary", action="append", type=pair_option, metavar="NAME=KIND",
                   help="meshes: the facet group NAME holds axis, roller_x, roller_y or fixed")
    p.add_argument("--wall", action="append", type=wall_option, metavar="PX,PY:NX,NY[:MU]",
                   help="meshes: a rigid wall through the point PX,PY m with normal NX,NY "
                   "(into the allowed side) and Coulomb friction MU (default 0)")
    p.add_argument("--mode", choices=["axisymmetric", "plane_strain"],
                   help="meshes: x[0] = r, x[1] = z (default) or plane strain")
    p.add_argument("--gravity", type=vector_option("m/s^2"), metavar="GX,GY",
                   help="meshes: body acceleration, m/s^2 (default 0,0)")
    return p


def numbers_option(text: str, count: int, unit: str, what: str) -> tuple[float, ...]:
    """``count`` comma-separated finite numbers, or an ArgumentTypeError naming ``what``."""
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(x) for x in values):
        raise argparse.ArgumentTypeError(f"{what}: expected {count} comma-separated numbers "
                                         f"({unit}), got {text!r}")
    return values


def vector_option(unit: str):
    """An argparse type: two comma-separated finite numbers in ``unit``."""

    def convert(text: str) -> tuple[float, float]:
        return numbers_option(text, 2, unit, "vector")

    convert.__name__ = "vector"
    return convert


def pair_option(text: str) -> tuple[str, str]:
    """An argparse type: NAME=VALUE."""
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name, value


def body_option(text: str) -> tuple[str, object]:
    """An argparse type: NAME=MATERIAL[:VX,VY] -> (NAME, Body)."""
    from .materials import PRESETS
    from .scene import Body

    name, spec = pair_option(text)
    material, _, velocity = spec.partition(":")
    if material not in PRESETS:
        raise argparse.ArgumentTypeError(f"body {name!r}: unknown material {material!r} "
                                         f"(presets: {', '.join(sorted(PRESETS))})")
    v = numbers_option(velocity, 2, "m/s", f"body {name!r} velocity") if velocity else (0, 0)
    return name, Body(PRESETS[material], v)


def wall_option(text: str):
    """An argparse type: PX,PY:NX,NY[:MU] -> RigidWall."""
    from .scene import RigidWall

    parts = text.split(":")
    if len(parts) not in (2, 3):
        raise argparse.ArgumentTypeError(f"wall: expected PX,PY:NX,NY[:MU], got {text!r}")
    point = numbers_option(parts[0], 2, "m", "wall point")
    normal = numbers_option(parts[1], 2, "1", "wall normal")
    mu = numbers_option(parts[2], 1, "1", "wall friction")[0] if len(parts) == 3 else 0.0
    try:
        return RigidWall(point, normal, friction=mu)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err))


#: Options that only some targets take: option -> the targets' kinds.
_ONLY = {"resolution": {"taylor"}, "diagonal": {"taylor"}, "no_rest_stop": {"taylor"},
         "particles_per_cell": {"taylor"}, "cell_size": {"rod", "mesh"}, "times": {"rod"},
         "sph_energy": {"rod"}, "restart": {"taylor", "rod"}, "velocity": {"taylor", "rod"},
         "body": {"mesh"}, "boundary": {"mesh"}, "wall": {"mesh"}, "mode": {"mesh"},
         "gravity": {"mesh", "scene"}}


def target_kind(target: str) -> str:
    """"taylor", "rod", "scene" (a .py file) or "mesh" (.geo/.msh)."""
    if target in CASES:
        return "taylor" if target == "taylor" else "rod"
    suffix = Path(target).suffix
    if suffix == ".py":
        return "scene"
    if suffix in (".geo", ".msh"):
        return "mesh"
    raise ValueError(f"target {target!r}: expected one of {', '.join(CASES)}, a scene file "
                     "(.py) or a gmsh mesh (.geo, .msh)")


def arguments(argv=None, prog: str = "fesph run") -> argparse.Namespace:
    """Parse ``fesph run`` arguments; an option the target does not take is an error."""
    p = run_parser(prog)
    args = parse(p, argv)
    try:
        kind = target_kind(args.target)
    except ValueError as err:
        p.error(str(err))
    for name, kinds in _ONLY.items():
        if getattr(args, name) not in (None, False) and kind not in kinds:
            p.error(f"argument --{name.replace('_', '-')}: not for {args.target!r} (only "
                    f"for {' / '.join(sorted(kinds))} targets)")
    if args.method and len(args.method) > 1 and kind != "rod":
        p.error(f"argument --method: one method for {args.target!r}, got {args.method}")
    if args.paraview is not None and args.paraview < 0:
        p.error(f"argument --paraview: must be >= 0, got {args.paraview}")
    if kind == "mesh" and args.cell_size and Path(args.target).suffix != ".geo":
        p.error(f"argument --cell-size: {args.target} is meshed already (only a .geo script "
                "is meshed here)")
    if kind == "mesh" and not args.body:
        p.error(f"{args.target}: name its bodies: --body NAME=MATERIAL:VX,VY (fesph materials)")
    args.kind = kind
    return args


def output_options(args: argparse.Namespace) -> dict:
    """The output keywords of :func:`~fesph_fenicsx.runs.taylor`, :func:`~fesph_fenicsx.
    runs.rod_target` and :func:`~fesph_fenicsx.runs.scene_run` from ``fesph run``'s
    arguments (the defaults of those functions where an option is not given)."""
    options = {"quiet": args.quiet, "checkpoint_every": args.checkpoint_every}
    if args.out is not None:
        options["out"] = args.out
    if args.paraview is not None:
        options["paraview"] = args.paraview
    if args.paraview_every is not None:
        options["paraview_every"] = args.paraview_every
    return options


def case_options(args: argparse.Namespace) -> dict:
    """The scene and run keywords of :func:`~fesph_fenicsx.runs.taylor_simulation` (taylor)
    or :func:`~fesph_fenicsx.runs.rod_target` (rods) from ``fesph run``'s arguments."""
    given = {"velocity": args.velocity, "restart": args.restart, "cfl": args.cfl}
    if args.kind == "taylor":
        given.update(method=args.method[0] if args.method else None, end_time=args.end_time,
                     resolution=args.resolution, diagonal=args.diagonal,
                     rest_fraction=None if args.no_rest_stop else 0.01,
                     particles_per_cell=args.particles_per_cell)
    else:
        if args.end_time is not None:
            raise SystemExit("fesph run: the rod cases end at their last figure time: give "
                             "--times, not --end-time")
        given.update(case=CASES[args.target], methods=args.method, times=args.times,
                     cell_size=args.cell_size, sph_energy=args.sph_energy)
    options = {k: v for k, v in given.items() if v is not None}
    if args.kind == "taylor":
        options["rest_fraction"] = given["rest_fraction"]  # (None: no rest stop)
    return options


def in_notebook() -> bool:
    """Whether this runs in an IPython kernel (a demo opened as a notebook: its
    ``__name__`` is "__main__" too, and its command line is the kernel's)."""
    return "ipykernel" in sys.modules


def demo_arguments(target: str, prog: str) -> argparse.Namespace | None:
    """A demo run as a script: its command line, the options of ``fesph run TARGET``. None
    in a notebook (:func:`in_notebook`), where the demo's own values stand."""
    if in_notebook():
        return None
    return arguments([target, *sys.argv[1:]], prog=prog)


def run(args: argparse.Namespace, comm) -> dict:
    """Collective. The run ``args`` (from :func:`arguments`) asks for; returns its summary."""
    from . import runs

    quiet_console(comm)
    if args.kind == "taylor":
        return runs.taylor(comm, **output_options(args), **case_options(args))
    if args.kind == "rod":
        return runs.rod_target(comm, **output_options(args), **case_options(args))
    from .solver import Settings

    scene = scene_from(args, comm)
    settings = Settings(method=args.method[0] if args.method else "coupled",
                        end_time=args.end_time or 50e-6, cfl=args.cfl, rest_fraction=None,
                        gravity=args.gravity or (0.0, 0.0))
    outputs = {"out": f"out_{Path(args.target).stem}", **output_options(args)}
    return runs.scene_run(scene, settings, target=str(args.target), **outputs)


def scene_from(args: argparse.Namespace, comm):
    """Collective. The scene of a scene file (its ``scene(comm)``) or of a gmsh mesh with the
    bodies, boundaries and walls of the options."""
    from .scene import Scene

    path = Path(args.target)
    if args.kind == "mesh":
        return Scene.from_file(path, comm, bodies=dict(args.body),
                               boundaries=dict(args.boundary or ()),
                               mode=args.mode or "axisymmetric", walls=tuple(args.wall or ()),
                               mesh_size=args.cell_size)
    import runpy

    if not path.is_file():
        raise FileNotFoundError(f"scene file {str(path)!r} does not exist")
    make = runpy.run_path(str(path), run_name="fesph_scene").get("scene")
    if not callable(make):
        raise ValueError(f"scene file {str(path)!r} defines no function scene(comm)")
    scene = make(comm)
    if not isinstance(scene, Scene):
        raise ValueError(f"scene file {str(path)!r}: scene(comm) returned {type(scene).__name__}"
                         ", not a fesph_fenicsx.Scene")
    return scene


def main(argv=None) -> int:
    """The ``fesph`` command. Returns its exit status (:func:`exit_status` for a run)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    top = argparse.ArgumentParser(prog="fesph", description=DESCRIPTION, epilog=EXAMPLES,
                                  formatter_class=argparse.RawDescriptionHelpFormatter)
    top.add_argument("command", choices=["run", "materials", "warm-up"])
    if not argv or argv[0] not in ("run", "materials", "warm-up"):
        top.parse_args(argv[:1])  # --help, or an unknown command: argparse's message
        return 2
    command, rest = argv[0], argv[1:]
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    if command == "materials":
        return _materials(rest, comm)
    if command == "warm-up":
        from .warmup import warm_up

        warm = argparse.ArgumentParser(prog="fesph warm-up",
                                       description="compile and cache every kernel")
        warm.add_argument("--quiet", action="store_true", help="print nothing")
        quiet_console(comm, notice=False)
        warm_up(comm, quiet=warm.parse_args(rest).quiet)
        return 0
    summary = run(arguments(rest), comm)
    return exit_status(summary["status"], summary["signal"] or 0)


def _materials(argv, comm) -> int:
    """``fesph materials``: the presets with their main parameters."""
    from .materials import PRESETS

    argparse.ArgumentParser(prog="fesph materials",
                            description="list the material presets").parse_args(argv)
    if comm.rank == 0:
        print(f"{'name':16s} {'rho0 kg/m^3':>12s} {'c0 m/s':>8s} {'G GPa':>7s} {'Y0 MPa':>7s}")
        for name, m in sorted(PRESETS.items()):
            print(f"{name:16s} {m.rho0:12.0f} {m.c0:8.0f} {m.G / 1e9:7.1f} {m.Y0 / 1e6:7.0f}")
    return 0
