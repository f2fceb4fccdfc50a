"""Side view of a CabRide episode (x–z plane, motion exaggerated): every body as the box of its
mass and inertia, wheels as circles, mounts as lines, the road profile under the tyres, and the
semi-active damper commands as bars. Drawn with matplotlib's Agg canvas (the ``plot`` extra);
``rgb_array`` frames are (FRAME_HEIGHT, FRAME_WIDTH, 3) uint8."""

from __future__ import annotations

import numpy as np

FRAME_WIDTH, FRAME_HEIGHT = 640, 360
EXAGGERATION = 10.0  # displacements and rotations are drawn this many times larger


def _box_size(mass, inertia):
    """Side lengths (x, z) of the uniform box with this mass and (diagonal of the) inertia."""
    ixx, iyy, izz = np.diag(inertia)
    lx = np.sqrt(max(6 * (iyy + izz - ixx) / mass, 1e-4))
    lz = np.sqrt(max(6 * (ixx + iyy - izz) / mass, 1e-4))
    return lx, lz


class Renderer:
    def __init__(self, model, spec, params):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.model, self.spec = model, spec
        topo, p = model.topology, model.params
        self.fig = Figure(figsize=(FRAME_WIDTH / 100, FRAME_HEIGHT / 100), dpi=100)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0.02, 0.05, 0.96, 0.9))
        self.bars = self.fig.add_axes((0.06, 0.7, 0.2, 0.22))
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
        from matplotlib.patches import Circle, Polygon

        topo, p = self.model.topology, self.model.params
        n = topo.n_dof
        q = np.asarray(state.sim.x[:n], dtype=float) if state is not None else np.zeros(n)
        k = int(state.k) if state is not None else 0
        ax = self.ax
        ax.clear()
        ax.set_xlim(*self.xlim)
        ax.set_ylim(-0.6, 3.4)
        ax.set_aspect("equal")
        ax.axis("off")
        # road: the front track ahead of and under the truck, from the episode's road channels
        if state is not None:
            road = np.asarray(state.road)
            v = float(state.speed)
            x_front = max(self.spec.x_tyre)
            xs = np.linspace(*self.xlim, 200)
            t_idx = np.clip(k + (xs - x_front) / (v * self.spec.config.dt), 0, road.shape[0] - 1)
            ax.fill_between(
                xs, -0.6, EXAGGERATION * np.interp(t_idx, np.arange(road.shape[0]), road[:, 0]), color="0.75"
            )
        for b in range(topo.n_bodies):
            c = self.cg[b]
            if b in self.wheels:
                x, z = self._point(q, b, c)
                ax.add_patch(Circle((x, z), self.radius[b], fc="0.25", ec="k"))
                continue
            lx, lz = self.sizes[b]
            corners = [c + np.array([sx * lx / 2, 0.0, sz * lz / 2]) for sx, sz in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            ax.add_patch(
                Polygon([self._point(q, b, pt) for pt in corners], closed=True, fc=f"C{b % 10}", ec="k", alpha=0.6)
            )
            ax.text(*self._point(q, b, c), topo.body_names[b], ha="center", va="center", fontsize=7)
        for m in range(len(topo.mount_names)):
            at = p["mount"]["at"][m]
            a = self._point(q, topo.mount_body[m], at)
            b = self._point(q, topo.mount_to[m], at) if topo.mount_to[m] >= 0 else (at[0], at[2])
            ax.plot([a[0], b[0]], [a[1], b[1]], color="k", lw=1.0)
        ax.set_title(f"t = {k * self.spec.config.dt:5.2f} s   (motion x{EXAGGERATION:g})", fontsize=9)
        # damper commands as bars
        self.bars.clear()
        c = np.asarray(state.sim.c) if state is not None else self.c_min
        frac = (c - self.c_min) / (self.c_max - self.c_min)
        names = [topo.mount_names[s.mount] for s in topo.semi_active]
        self.bars.bar(range(len(frac)), frac, color="C3")
        self.bars.set_ylim(0, 1)
        self.bars.set_xticks(range(len(frac)), names, fontsize=6, rotation=30)
        self.bars.set_yticks([0, 1], ["min", "max"], fontsize=6)
        self.bars.set_title("damping", fontsize=7)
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
    """``python -m envs.render OUT.png``: the README's frame (truck48, class C at 60 km/h, road seed
    1, tuned-range skyhook, t = 2.5 s)."""
    import sys

    import gymnasium as gym
    import matplotlib.image

    from .policies import ReferencePolicy

    out = (argv if argv is not None else sys.argv[1:]) or ["cabride_frame.png"]
    env = gym.make("envs:CabRide-v0", render_mode="rgb_array")  # (by its id: this module lies below envs.cabride)
    obs, _ = env.reset(seed=0, options={"road_class": "C", "speed": 60.0, "road_seed": 1})
    policy = ReferencePolicy("skyhook", env, {"c_sky": 5400.0})
    for _ in range(250):
        obs, *_ = env.step(policy.predict(obs)[0])
    matplotlib.image.imsave(out[0], env.render())
    print(f"wrote {out[0]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
