"""Side view of a CabRide episode (x–z plane, motion exaggerated): every body as the box of its
mass and inertia, wheels as circles, mounts as lines, the road profile under the tyres, and the
semi-active damper commands as bars. Drawn with matplotlib's Agg canvas (the ``plot`` extra);
``rgb_array`` frames are (FRAME_HEIGHT, FRAME_WIDTH, 3) uint8. Displacements are drawn
EXAGGERATION times larger, the road's too; a tyre is drawn from its wheel's centre down to the
road under it (its deflection, exaggerated alike, squashes it instead of sinking it into the road).

    python -m envs.render [OUT.png] [--time 2.5] [--road-class C] [--speed 60] [--road-seed 1]"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vehjax.extras import needs_extra

FRAME_WIDTH, FRAME_HEIGHT = 1280, 720
EXAGGERATION = 10.0  # displacements and rotations are drawn this many times larger


def _box_size(mass, inertia):
    """Side lengths (x, z) of the uniform box with this mass and (diagonal of the) inertia."""
    ixx, iyy, izz = np.diag(inertia)
    lx = np.sqrt(max(6 * (iyy + izz - ixx) / mass, 1e-4))
    lz = np.sqrt(max(6 * (ixx + iyy - izz) / mass, 1e-4))
    return lx, lz


class Renderer:
    def __init__(self, model, spec, params):
        with needs_extra("plot", "rendering needs matplotlib"):
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

        self.model, self.spec = model, spec
        topo, p = model.topology, model.params
        self.fig = Figure(figsize=(FRAME_WIDTH / 100, FRAME_HEIGHT / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.05, 0.09, 0.74, 0.84))
        self.bars = self.fig.add_axes((0.84, 0.5, 0.14, 0.34))
        road_body = {topo.mount_body[m] for m in range(len(topo.mount_names)) if topo.mount_road[m] >= 0}
        self.wheels = sorted(road_body)
        self.cg = p["body"]["cg"]
        self.sizes = [_box_size(m, J) for m, J in zip(p["body"]["mass"], p["body"]["inertia"])]
        self.radius = {b: self.cg[b, 2] for b in self.wheels}
        self.c_min, self.c_max = np.asarray(params.sys.c_min), np.asarray(params.sys.c_max)
        x = self.cg[:, 0]
        self.xlim = (x.min() - 2.0, x.max() + 2.5)
        self._window = None

    def _point(self, q, body, at):
        """Displaced (x, z) of point ``at`` on ``body`` (exaggerated small motion)."""
        t, th = q[6 * body : 6 * body + 3], q[6 * body + 3 : 6 * body + 6]
        r = at - self.cg[body]
        u = EXAGGERATION * (t + np.cross(th, r))
        return at[0] + u[0], at[2] + u[2]

    def draw(self, state) -> np.ndarray:
        from matplotlib.patches import Circle, Ellipse, Polygon

        topo, p = self.model.topology, self.model.params
        n = topo.n_dof
        q = np.asarray(state.sim.x[:n], dtype=float) if state is not None else np.zeros(n)
        k = int(state.k) if state is not None else 0
        ax = self.ax
        ax.clear()
        ax.set_xlim(*self.xlim)
        ax.set_ylim(-0.6, 3.4)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m] (forward)", fontsize=11)
        ax.set_ylabel(f"z [m] (motion x{EXAGGERATION:g})", fontsize=11)
        ax.tick_params(labelsize=10)
        # road: the front track ahead of and under the truck, from the episode's road channels
        road_at = lambda x: 0.0  # noqa: E731 (before a reset: flat)
        if state is not None:
            road = np.asarray(state.road)
            v = float(state.speed)
            x_front = max(self.spec.x_tyre)

            def road_at(x):  # the exaggerated height of the front track at x (m)
                t_idx = np.clip(k + (x - x_front) / (v * self.spec.config.dt), 0, road.shape[0] - 1)
                return EXAGGERATION * np.interp(t_idx, np.arange(road.shape[0]), road[:, 0])

            xs = np.linspace(*self.xlim, 400)
            ax.fill_between(xs, -0.6, road_at(xs), color="0.75")
        for b in range(topo.n_bodies):
            c = self.cg[b]
            if b in self.wheels:
                x, z = self._point(q, b, c)
                ground = float(road_at(x))  # a tyre reaches the road: its deflection squashes it
                r = self.radius[b]
                ax.add_patch(Ellipse((x, (z + ground + r) / 2), 2 * r, z + r - ground, fc="0.25", ec="k"))
                ax.add_patch(Circle((x, z), 0.35 * r, fc="0.6", ec="k"))
                continue
            lx, lz = self.sizes[b]
            corners = [c + np.array([sx * lx / 2, 0.0, sz * lz / 2]) for sx, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            ax.add_patch(
                Polygon([self._point(q, b, pt) for pt in corners], closed=True, fc=f"C{b % 10}", ec="k", alpha=0.6)
            )
            ax.text(*self._point(q, b, c), topo.body_names[b], ha="center", va="center", fontsize=10)
        for m in range(len(topo.mount_names)):
            at = p["mount"]["at"][m]
            a = self._point(q, topo.mount_body[m], at)
            b = self._point(q, topo.mount_to[m], at) if topo.mount_to[m] >= 0 else (at[0], at[2])
            ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=1.0)
        ax.set_title(f"t = {k * self.spec.config.dt:5.2f} s   (displacements drawn x{EXAGGERATION:g})", fontsize=12)
        # damper commands as bars
        self.bars.clear()
        c = np.asarray(state.sim.c) if state is not None else self.c_min
        frac = (c - self.c_min) / (self.c_max - self.c_min)
        names = [topo.mount_names[s.mount] for s in topo.semi_active]
        self.bars.bar(range(len(frac)), frac, color="C3")
        self.bars.set_ylim(0, 1)
        self.bars.set_xticks(range(len(frac)), names, fontsize=9, rotation=30)
        lo, hi = self.c_min.min() / 1e3, self.c_max.max() / 1e3
        self.bars.set_yticks([0, 1], [f"min {lo:g}", f"max {hi:g}"], fontsize=9)
        self.bars.set_title("damping [kN s/m]", fontsize=10)
        self.canvas.draw()
        frame = np.asarray(self.canvas.buffer_rgba())[:, :, :3]
        return np.ascontiguousarray(frame)

    def show(self, frame):
        """``human`` mode: show the frame in a matplotlib window."""
        import matplotlib.pyplot as plt

        if self._window is None:
            self._window = plt.figure("CabRide-v0")
            self._image = self._window.add_axes((0, 0, 1, 1)).imshow(frame)
            self._window.axes[0].axis("off")
            plt.show(block=False)
        self._image.set_data(frame)
        plt.pause(1 / 25)

    def close(self):
        if self._window is not None:
            import matplotlib.pyplot as plt

            plt.close(self._window)
            self._window = None


def main(argv=None) -> int:
    """``python -m envs.render [OUT.png]``: one frame of an episode (default: the README's, truck48
    on class C at 60 km/h, road seed 1, skyhook at c_sky 5.4 kN s/m, t = 2.5 s). Exit status 2 on
    a bad argument or without the ``plot`` extra, before anything runs."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m envs.render", description='One frame of a CabRide episode, as render_mode="rgb_array" draws it.'
    )
    parser.add_argument("out", nargs="?", default="cabride_frame.png", help="the image file (default %(default)s)")
    parser.add_argument("--time", type=float, default=2.5, help="s into the episode (default %(default)s)")
    parser.add_argument("--road-class", default="C", help="ISO 8608 class (default %(default)s)")
    parser.add_argument("--speed", type=float, default=60.0, help="km/h (default %(default)s)")
    parser.add_argument("--road-seed", type=int, default=1, help="(default %(default)s)")
    args = parser.parse_args(argv)
    try:
        with needs_extra("plot", "rendering needs matplotlib"):
            import matplotlib.image
            from PIL import Image
    except ImportError as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if Path(args.out).suffix.lower() not in Image.registered_extensions():
        parser.error(f"{args.out}: not an image file name (.png, .jpg, …)")
    if not Path(args.out).resolve().parent.is_dir():
        parser.error(f"{args.out}: no such directory")

    import gymnasium as gym

    from .policies import ReferencePolicy

    env = gym.make("envs:CabRide-v0", render_mode="rgb_array")  # (by its id: this module lies below envs.cabride)
    steps = round(args.time / env.unwrapped.config.dt)
    if not 0 <= steps <= env.unwrapped.config.n_steps:
        parser.error(f"--time {args.time}: must be within the episode (0 to {env.unwrapped.config.duration} s)")
    try:
        options = {"road_class": args.road_class, "speed": args.speed, "road_seed": args.road_seed}
        obs, _ = env.reset(seed=0, options=options)
    except ValueError as err:
        parser.error(str(err))
    policy = ReferencePolicy("skyhook", env, {"c_sky": 5400.0})
    for _ in range(steps):
        obs, *_ = env.step(policy.predict(obs)[0])
    matplotlib.image.imsave(args.out, env.render())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
