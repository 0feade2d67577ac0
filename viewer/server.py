"""``wmgen view``: the viser server and each browser tab's controls.

``ViewerServer(ViewConfig)`` loads the checkpoint, its decoders and (optionally) a
dataset *before* any socket opens, so bad flags fail with one line. ``start()`` binds
``host:port`` (127.0.0.1 by default; a port in use is an error, never silently moved)
and gives every browser tab that connects its own ``ClientApp``: a ``ViewerSession``
(``viewer.app``), its own GUI handles (``client.gui``), its own 3D scene
(``client.scene``) and one worker thread. GUI callbacks only put commands on the
worker's queue, so the page stays responsive while the model runs; the worker steps
the session, then pushes the frames as JPEG (``gui.add_image(format="jpeg")``) and
the scene in one ``client.atomic()`` batch. ``serve_forever()`` returns on SIGTERM or
Ctrl-C after ``stop()``.

Security (docs/viewer.md, "Security"): every HTTP request and websocket handshake passes
``RequestGuard`` before viser sees it (Host, Origin, and the URL token for a non-loopback
``--host``); export names are chosen by the server (``viewer.export.export_timeline``).

Client lifecycle: viser's connect and disconnect callbacks are coroutines here, so they run
in order on its event loop and cannot race. Connecting only creates a ``ClientApp`` (or,
past ``max_clients``, shows a "viewer full" note); its worker thread builds the GUI, waits
``SETTLE_S`` and starts the first episode only if the client is still connected. A
disconnect stops the worker (it also notices a closed connection on its own), and
``stop()`` stops every worker at once with short joins.

The "truth (simulator)" checkbox (off by default: the simulator's step costs more than the
model's) adds a third tile to the camera and BEV images, the simulator under the same
applied actions (``ViewerSession.truth``), and the BEV IoU of the decoded frame against it
to the status; a recorded episode says it has no simulator.

3D scene (ego frame of the step under the cursor: x forward, y left, z up, metres):
the decoded BEV as a textured plane on the ground, the ego as a box at the origin,
the timeline's ego path in magenta (warm-up = recorded poses, imagined steps = the
kinematic bicycle of the applied actions, see ``viewer.frames``) and the recorded
drive's path in green.
"""

from __future__ import annotations

import math
import queue
import secrets
import signal
import socket
import threading
import time
import traceback
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from wmgen.viewer import frames as fr
from wmgen.viewer.app import PUSH_DEG, TAPS, Command, ViewerSession
from wmgen.viewer.export import EXPORT_SUFFIXES
from wmgen.viewer.guard import LOOPBACK_HOSTS, WILDCARD_HOSTS, RequestGuard, guarded_serve
from wmgen.viewer.truth import UNAVAILABLE, readout

from wmgen.errors import WmgenError

CONTROL_MODES = ("policy", "manual")
TAP_LABELS = {
    "◀ left": "left",
    "▶ right": "right",
    "▲ accelerate": "accelerate",
    "▼ brake": "brake",
}
SETTLE_S = 0.25  # a client must stay connected this long after its GUI is sent to get an episode
STOP_S = 2.0  # stop(): the whole shutdown's budget (SIGTERM must exit within 3 s)


@dataclass(frozen=True)
class ViewConfig:
    checkpoint: str = "checkpoints/small-wm"
    decoder: str = "stylegan"
    decoder_checkpoint: str | None = None  # a `wmgen train-decoder` folder (e.g. diffusion)
    data: str | None = None  # dataset for recorded episodes; None = fresh drives only
    host: str = "127.0.0.1"
    port: int = 8080  # 0 = any free port (tests)
    export_dir: str = "out/viewer-exports"  # out/ is ignored by git
    max_clients: int = 8  # tabs served at once; more get a "viewer full" note and no episode
    warmup: int = 4  # real frames the posterior filters before imagination starts
    fresh_frames: int = 60  # real frames driven for a fresh episode (compared while they last)
    fps: float = 10.0  # imagined steps per second while playing
    image_height: int = 160  # px of each GUI tile
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--port must be in 0..65535, got {self.port}")
        if self.warmup < 1:
            raise ValueError(f"--warmup must be >= 1, got {self.warmup}")
        if not 0 < self.fps <= 30:
            raise ValueError(f"fps must be in (0, 30], got {self.fps}")
        if self.max_clients < 1:
            raise ValueError(f"--max-clients must be >= 1, got {self.max_clients}")

    @property
    def needs_token(self) -> bool:
        """Any --host but the loopback defaults: the URL must carry the printed token."""
        return self.host not in LOOPBACK_HOSTS


def _check_port(host: str, port: int) -> None:
    if port == 0:
        return
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(
            socket.SOL_SOCKET, socket.SO_REUSEADDR, 1
        )  # as asyncio binds: TIME_WAIT is fine
        try:
            s.bind((host, port))
        except OSError as e:
            raise WmgenError(
                f"port {port} on {host} is in use or not available ({e.strerror}); "
                f"pick another with --port, e.g. --port {port + 1}"
            ) from None


class ViewerServer:
    """The model, its decoders, the dataset, and one ``ClientApp`` per connected tab."""

    def __init__(self, cfg: ViewConfig) -> None:
        from wmgen.model.pretrained import load_world_model
        from wmgen.studio.decoding import resolve_decoder
        from wmgen.studio.episodes import recorded_drives

        self.cfg = cfg
        self.model, self.meta = load_world_model(cfg.checkpoint)
        if self.model.cfg.mode == "bc":
            raise WmgenError(
                f"{cfg.checkpoint}: a behaviour-cloning checkpoint (mode bc) has no prior, so it "
                "cannot "
                "imagine; give a world-model run (mode wm), e.g. --checkpoint checkpoints/small-wm"
            )
        own = self.model.cfg.decoder
        self.decoders = {own: resolve_decoder(self.model, own)}
        if cfg.decoder != own or cfg.decoder_checkpoint:
            self.decoders[cfg.decoder] = resolve_decoder(
                self.model, cfg.decoder, cfg.decoder_checkpoint, model_checkpoint=cfg.checkpoint
            )
        self.default_decoder = cfg.decoder
        self.drives = recorded_drives(cfg.data) if cfg.data else []
        if cfg.data and not self.drives:
            raise WmgenError(
                f"{cfg.data}: the dataset has no finished drives (see `wmgen info {cfg.data}`)"
            )
        self.server = None
        self.port: int | None = None
        self.token = secrets.token_urlsafe(24) if cfg.needs_token else None
        self.guard = RequestGuard(cfg.host, self.token)
        self.apps: dict[int, ClientApp] = {}  # connected clients with a worker
        # workers still running: a gone client's worker may be finishing its job
        self.workers: set[ClientApp] = set()
        self.refused_full = 0  # clients shown "viewer full" (for tests)
        self._lock = threading.Lock()
        self._closing = False
        self._stopped = threading.Event()

    @property
    def url(self) -> str:
        host = self.cfg.host if self.cfg.host not in WILDCARD_HOSTS else "localhost"
        host = f"[{host}]" if ":" in host else host
        query = f"/?token={self.token}" if self.token else ""
        return f"http://{host}:{self.port}{query}"

    def start(self) -> str:
        import viser

        _check_port(self.cfg.host, self.cfg.port)
        # a worker may still send a message or two to a tab that has just closed before it
        # notices (``ClientApp.running``): expected here, and viser drops them
        warnings.filterwarnings(
            "ignore", message=r"Queued a \w+ on a closed connection", category=UserWarning
        )
        with guarded_serve(self.guard):
            self.server = viser.ViserServer(
                host=self.cfg.host, port=self.cfg.port, label="wmgen view", verbose=False
            )
        if not self.guard.installed:  # fail closed: never serve without the request check
            self.server.stop()
            self.server = None
            raise WmgenError(
                f"viser {viser.__version__}: the viewer could not put its request check in front "
                "of viser's server; install the viser version of pyproject.toml (1.1.1)"
            )
        if self.cfg.port and self.server.get_port() != self.cfg.port:  # lost a race for the port
            self.server.stop()
            raise WmgenError(f"port {self.cfg.port} is in use; pick another with --port")
        self.port = self.server.get_port()
        self.server.initial_camera.position = (-22.0, 0.0, 26.0)
        self.server.initial_camera.look_at = (8.0, 0.0, 0.0)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        return self.url

    def connection_open(self, client) -> bool:
        """Whether ``client``'s websocket is still open. viser 1.1.1 drops a client's state from
        ``_client_state_from_id`` as its socket closes, before any disconnect callback; a camera
        message read just before the close can still announce such a client afterwards."""
        server = self.server
        if server is None:
            return False
        states = getattr(server._websock_server, "_client_state_from_id", None)
        return True if states is None else client.client_id in states

    # viser runs coroutine callbacks on its event loop, one after another: connect and
    # disconnect of one client cannot interleave. Neither blocks: no model work, no joins.

    async def _connect(self, client) -> None:
        with self._lock:
            if self._closing or not self.connection_open(client):
                return
            full = len(self.workers) >= self.cfg.max_clients
            if not full:
                app = ClientApp(self, client)
                self.apps[client.client_id] = app
                self.workers.add(app)
            else:
                self.refused_full += 1
        if full:
            client.gui.add_markdown(
                f"**This viewer is full**: it serves {self.cfg.max_clients} tabs at once "
                "(`wmgen view --max-clients`). Close another viewer tab, then reload this page."
            )
        else:
            app.start()

    async def _disconnect(self, client) -> None:
        with self._lock:
            app = self.apps.pop(client.client_id, None)
        if app is not None:
            app.stop()

    def _worker_done(self, app: ClientApp) -> None:
        """Called by a worker thread as it ends: its slot is free again."""
        with self._lock:
            self.workers.discard(app)
            if self.apps.get(app.client.client_id) is app:
                del self.apps[app.client.client_id]

    def stop(self, timeout: float = STOP_S) -> None:
        """Stop every worker at once, then viser; returns within about ``timeout`` seconds
        whatever the workers are doing (they are daemon threads and end after their job)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            self._closing = True
            apps, self.apps = list(self.workers), {}
        for app in apps:
            app.stop()
        server, self.server = self.server, None
        if server is not None:  # viser's stop() may wait on slow sockets: bounded here
            stopper = threading.Thread(target=server.stop, name="wmgen-view-stop", daemon=True)
            stopper.start()
            stopper.join(max(0.1, deadline - time.monotonic() - 0.2))
        for app in apps:
            app.join(max(0.0, deadline - time.monotonic()))
        self._stopped.set()

    def serve_forever(self, on_ready: Callable[[], None] | None = None) -> None:
        """Block until SIGTERM / Ctrl-C (or ``stop()`` from another thread), then stop.

        ``on_ready`` runs once the signal handlers are installed: announce the URL there, so
        a signal sent as soon as the URL is seen already stops the server cleanly."""

        def _handler(signum, frame):  # viser 1.1's server alone does not stop on SIGTERM
            self._stopped.set()

        old = {s: signal.signal(s, _handler) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            if on_ready is not None:
                on_ready()
            while not self._stopped.wait(0.5):
                pass
        finally:
            try:
                self.stop()  # the handlers stay: a second signal during stop() changes nothing
            finally:
                for s, h in old.items():
                    signal.signal(s, h)


class ClientApp:
    """One browser tab: its session, GUI handles, 3D scene and worker thread. Created on
    viser's event loop, so it does nothing there: the worker builds the GUI (``_run``)."""

    def __init__(self, owner: ViewerServer, client) -> None:
        self.owner, self.client, self.cfg = owner, client, owner.cfg
        self.session = ViewerSession(
            owner.model, owner.decoders, owner.meta.get("sensors"), owner.cfg.warmup
        )
        self.session.set_decoder(owner.default_decoder)
        self.jobs: queue.Queue = queue.Queue()
        self.playing = False
        self.last_export = ""
        self.frames_sent = 0  # for tests and the benchmark
        self._quit = threading.Event()
        self._thread = threading.Thread(
            target=self._run, name=f"wmgen-view-{client.client_id}", daemon=True
        )
        self._alive = True

    # ------------------------------------------------------------------ GUI

    def _build_gui(self) -> None:
        gui, o = self.client.gui, self.owner
        gui.configure_theme(control_width="large")
        self.gui_status = gui.add_markdown("**starting…**")
        self.gui_truth = gui.add_checkbox(
            "truth (simulator)",
            False,
            hint="show what the simulator does under the same applied actions (fresh episodes)",
        )
        blank = np.zeros((self.cfg.image_height, 2 * self.cfg.image_height, 3), np.uint8)
        q = self.cfg.jpeg_quality
        self.gui_camera = gui.add_image(blank, label="camera", format="jpeg", jpeg_quality=q)
        self.gui_bev = gui.add_image(blank, label="BEV", format="jpeg", jpeg_quality=q)
        with gui.add_folder("Drive"):
            self.gui_control = gui.add_dropdown(
                "control",
                CONTROL_MODES,
                initial_value="policy",
                hint="what Play and Step apply: the policy or the sliders",
            )
            self.gui_steer = gui.add_slider("steering °", -45.0, 45.0, 1.0, 0.0, hint="+ = left")
            self.gui_accel = gui.add_slider("acceleration", -1.0, 1.0, 0.05, 0.0, hint="× 5 m/s²")
            self.gui_taps = gui.add_button_group("tap = one step", list(TAP_LABELS))
            self.gui_push_l = gui.add_button(f"push {PUSH_DEG:.0f}° left")
            self.gui_push_r = gui.add_button(f"push {PUSH_DEG:.0f}° right")
        with gui.add_folder("Timeline"):
            self.gui_play = gui.add_button("▶ play")
            self.gui_step = gui.add_button("step")
            self.gui_scrub = gui.add_slider("timeline step", 0, 1, 1, 0)
            self.gui_branch = gui.add_button(
                "branch here", hint="cut the future after this step (kept as a branch)"
            )
            self.gui_restore = gui.add_button("restore last branch")
            self.gui_reset = gui.add_button("reset")
        with gui.add_folder("Decoder"):
            self.gui_decoder = gui.add_dropdown(
                "decoder", tuple(o.decoders), initial_value=o.default_decoder
            )
            temporal = any(d.takes_steps for d in o.decoders.values())
            self.gui_dsteps = gui.add_slider("diffusion steps", 1, 50, 1, 4, visible=temporal)
        with gui.add_folder("Episode", expand_by_default=False):
            options = ("recorded", "fresh") if o.drives else ("fresh",)
            self.gui_source = gui.add_dropdown("source", options, initial_value=options[0])
            first = int(o.drives[0]["index"]) if o.drives else 0
            self.gui_drive = gui.add_number(
                "recorded drive", first, min=0, step=1, visible=bool(o.drives)
            )
            from wmgen.sim.scenarios import SCENARIOS

            self.gui_scenario = gui.add_dropdown(
                "scenario", tuple(SCENARIOS), initial_value="highway"
            )
            self.gui_seed = gui.add_number("seed", 0, min=0, step=1)
            self.gui_start = gui.add_button("start episode")
        with gui.add_folder("Export", expand_by_default=False):
            self.gui_export = gui.add_button_group("export rollout", list(EXPORT_SUFFIXES))
            self.gui_export_md = gui.add_markdown(
                f"files go to `{Path(self.cfg.export_dir).resolve()}`"
            )
        self._wire()
        self.client.scene.add_grid(
            "/grid", width=80, height=80, cell_size=5.0, position=(0, 0, -0.02)
        )
        self.client.scene.add_box(
            "/ego", color=(255, 150, 40), dimensions=(5.0, 2.0, 1.5), position=(0, 0, 0.75)
        )

    def _wire(self) -> None:
        put = self.jobs.put
        self.gui_taps.on_click(lambda e: put(("tap", TAP_LABELS[e.target.value])))
        self.gui_push_l.on_click(lambda _: put(("push", PUSH_DEG)))
        self.gui_push_r.on_click(lambda _: put(("push", -PUSH_DEG)))
        self.gui_play.on_click(lambda _: put(("play", None)))
        self.gui_step.on_click(lambda _: put(("step", None)))
        self.gui_branch.on_click(lambda _: put(("branch", None)))
        self.gui_restore.on_click(lambda _: put(("restore", None)))
        self.gui_reset.on_click(lambda _: put(("reset", None)))
        self.gui_start.on_click(lambda _: put(("start", None)))

        def export(e) -> None:  # the value comes from the client: only a known suffix passes
            value = e.target.value
            if value in EXPORT_SUFFIXES:
                put(("export", value))

        self.gui_export.on_click(export)
        self.gui_decoder.on_update(lambda _: put(("decoder", None)))
        self.gui_dsteps.on_update(lambda _: put(("decoder", None)))
        self.gui_truth.on_update(lambda _: put(("truth", None)))

        def scrub(e) -> None:
            if e.client is not None:  # a person moved it (server-side updates have no client)
                put(("scrub", int(e.target.value)))

        self.gui_scrub.on_update(scrub)

    # ------------------------------------------------------------------ worker

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        """Ask the worker to end (it finishes the job in hand first); never blocks."""
        self._alive = False
        self._quit.set()
        self.jobs.put(("quit", None))

    def join(self, timeout: float) -> None:
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._alive and self.owner.connection_open(self.client)

    def _run(self) -> None:
        try:
            self._build_gui()
            if not self.running:  # gone while the GUI was sent
                return
            self.jobs.put(("start", None))  # first in the queue, ahead of any early click
            # the first episode only for a client that stays: a tab opened and closed at once
            # (or a burst of bare connections) costs a GUI, never a drive
            self.client.flush()
            if not self._quit.wait(SETTLE_S) and self.running:
                self._loop()
        except Exception:  # noqa: BLE001 - a closed connection mid-build is not worth a traceback
            if self.running:
                traceback.print_exc()
        finally:
            self._alive = False
            self.session.close()
            self.owner._worker_done(self)

    def _loop(self) -> None:
        period = 1.0 / self.cfg.fps
        while self.running:
            busy = self.playing or bool(self.session.state.pending)
            try:
                job = self.jobs.get(timeout=period if busy else 0.5)
            except queue.Empty:
                job = ("tick", None) if busy else None
            if job is None:
                continue
            if job[0] == "quit":
                return
            try:
                self._do(*job)
                if not self.running:  # the tab closed while the model ran
                    return
                self._render()
            except (WmgenError, ValueError, FileNotFoundError) as e:
                self.playing = False
                self.gui_play.label = "▶ play"
                self.gui_status.content = f"**error:** {e}"
            except Exception as e:  # noqa: BLE001 - keep the tab alive; traceback to the log
                if not self.running:
                    return
                traceback.print_exc()
                self.playing = False
                self.gui_status.content = f"**internal error:** {type(e).__name__}: {e}"

    def _manual(self) -> Command:
        return Command("manual", float(self.gui_steer.value), float(self.gui_accel.value))

    def _do(self, kind: str, arg) -> None:
        s = self.session
        if kind == "start":
            self.playing = False
            self.gui_status.content = (
                "**starting the episode…** (the expert drives, the posterior warms up)"
            )
            if self.gui_source.value == "recorded":
                s.start_recorded(self.cfg.data, int(self.gui_drive.value))
            else:
                s.start_fresh(
                    self.gui_scenario.value, int(self.gui_seed.value), self.cfg.fresh_frames
                )
        elif kind == "tick":
            mode = self.gui_control.value
            s.step(Command("policy") if mode == "policy" else self._manual())
        elif kind == "step":
            s.step(Command("policy") if self.gui_control.value == "policy" else self._manual())
        elif kind == "tap":
            steer, accel = TAPS[arg]
            s.step(Command("manual", steer, accel))
        elif kind == "push":
            s.queue_push(arg)
            s.step()  # the first push step now; the rest play out at the tick rate
        elif kind == "play":
            self.playing = not self.playing
            self.gui_play.label = "⏸ pause" if self.playing else "▶ play"
        elif kind == "scrub":
            self.playing = False
            self.gui_play.label = "▶ play"
            s.scrub(min(arg, len(s.state.steps) - 1))
        elif kind == "branch":
            s.branch()
        elif kind == "restore":
            s.restore_branch()
        elif kind == "reset":
            s.reset()
        elif kind == "truth":
            pass  # the checkbox changed: the frame is rendered again below, with or without truth
        elif kind == "set_decoder":  # from code (benchmark): select a decoder by name
            self.gui_decoder.value = arg
        elif kind == "decoder":
            name = self.gui_decoder.value
            temporal = self.owner.decoders[name].takes_steps
            steps = min(max(int(self.gui_dsteps.value), 1), 50)  # the slider's range: a raw
            s.set_decoder(name, steps if temporal else None)  # client may send any number
        elif kind == "export":  # arg: one of EXPORT_SUFFIXES, checked in _wire
            from wmgen.viewer.export import export_timeline

            meta = {"checkpoint": str(self.owner.meta.get("path"))}
            path = export_timeline(s, self.cfg.export_dir, arg, meta)
            self.last_export = str(path)
            self.gui_export_md.content = f"wrote `{self.last_export}`"

    def _render(self) -> None:
        s, h = self.session, self.cfg.image_height
        if s.state.episode is None:
            return
        st, rec = s.state, s.current
        show_truth = bool(self.gui_truth.value)
        f = s.frame(truth=show_truth)
        imagined, recorded = s.path()
        bev_cfg = _bev_config(self.owner.meta.get("sensors"), st.episode.bev.shape[1])
        dec_bev = fr.draw_path(
            fr.upscale_nearest(f["decoded_bev"], 4), bev_cfg, imagined, colour=(255, 0, 255)
        )
        truth_cam = truth_bev = None
        truth_line = ""
        if show_truth and s.has_truth:
            truth_cam, truth_bev = f["truth_rgb"], f["truth_bev"]
            truth_line = f"\n\ntruth (simulator): {readout(s.truth_agreement(), s.truth())}"
        elif show_truth:
            truth_cam = truth_bev = "no simulator"
            truth_line = f"\n\n{UNAVAILABLE}"
        cam = fr.pair(f["real_rgb"], f["decoded_rgb"], h, "camera", st.decoder, truth_cam)
        bev = fr.pair(f["real_bev"], dec_bev, h, "BEV", st.decoder, truth_bev)
        a = rec.applied
        applied = "—" if a is None else f"{a[0] * 45:+.0f}°, {a[1]:+.2f}"
        kl = "—" if math.isnan(rec.kl) else f"{rec.kl:.2f} nats"
        status = (
            f"**step {st.cursor}** / {len(st.steps) - 1} · t = {rec.t} · {rec.kind} "
            f"({rec.source})"
            f"{' · ▶ playing' if self.playing else ''}\n\n"
            f"applied: {applied} · policy: {rec.policy_action[0] * 45:+.0f}°, "
            f"{rec.policy_action[1]:+.2f}\n\n"
            f"prior std {rec.prior_std:.3f} · KL(q‖p) {kl} · speed {rec.speed:.1f} m/s\n\n"
            f"episode `{st.episode.source}` ({st.episode.frames} real frames, warm-up {st.warmup})"
            f" · branches kept {len(st.branches)}"
            f"{truth_line}"
        )
        extent = bev_cfg.size * bev_cfg.resolution
        with self.client.atomic():
            self.gui_camera.image = cam
            self.gui_bev.image = bev
            self.gui_status.content = status
            self.gui_scrub.max = max(1, len(st.steps) - 1)
            self.gui_scrub.value = st.cursor
            sc = self.client.scene
            # viser lays an image's rows along its local -y: flip the rows, then turn the plane
            # by -90° about z, so that image up = ego forward (+x) and image right = ego right (-y)
            sc.add_image(
                "/bev",
                np.ascontiguousarray(np.flipud(fr.upscale_nearest(f["decoded_bev"], 4))),
                extent,
                extent,
                format="jpeg",
                position=((bev_cfg.ego_row - 0.5) * extent, 0.0, 0.0),
                wxyz=(math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)),
            )
            _polyline(sc, "/path/imagined", imagined, (255, 0, 255), 0.35)
            _polyline(sc, "/path/recorded", recorded, (60, 200, 90), 0.2)
        self.frames_sent += 1


def _bev_config(sensors: dict | None, size: int):
    from wmgen.sim.config import BEVConfig, SensorConfig

    if sensors:
        return SensorConfig.from_dict(sensors).bev
    return BEVConfig(size=size)


def _polyline(scene, name: str, xy: np.ndarray, colour, thickness: float) -> None:
    if len(xy) < 2:
        return
    pts = np.concatenate([xy, np.full((len(xy), 1), 0.1)], axis=1).astype(np.float32)  # (N, 3)
    segments = np.stack([pts[:-1], pts[1:]], axis=1)  # (N-1, 2, 3)
    scene.add_line_segments(name, segments, colour, thickness=thickness)
