"""``wmgen view``: the viser server and each browser tab's controls.

``ViewerServer(ViewConfig)`` loads the checkpoint, its decoder menu
(``viewer.decoder_menu``: the given decoder folders, the ones shipped for the checkpoint and
the jointly trained one) and (optionally) a dataset *before* any socket opens, so bad flags
fail with one line. ``start()`` binds
``host:port`` (127.0.0.1 by default; a port in use is an error, never silently moved)
and gives every browser tab that connects its own ``ClientApp``: a ``ViewerSession``
(``viewer.app``), its own GUI handles (``client.gui``), its own 3D scene
(``client.scene``) and one worker thread. GUI callbacks only put commands on the
worker's queue, so the page stays responsive while the model runs. The worker runs every
queued job before it draws (a newer step supersedes an older pending frame, nothing is
queued up), then sends the GUI — frames as JPEG (``gui.add_image(format="jpeg")``), status,
dream-meter — as one ``client.atomic()`` batch of GUI messages only, which viser's page
applies at once, without waiting for a 3D frame. The 3D scene follows ``SCENE_GAP_S`` later
in a batch of its own, unless a newer job came in meanwhile (then it waits for that job's
frame); only what changed is sent (``SceneView``), and the "3D scene" checkbox turns it
off. ``serve_forever()`` returns on SIGTERM or Ctrl-C after ``stop()``.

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

A/B mode (checkbox, Decoder folder): the camera and BEV images show the same step through
two decoders side by side, each tile titled with its decoder and its measured ms/frame
(``ViewerSession.ms_per_frame``).

Dream-meter: a gauge of how far imagination has drifted from observation at the cursor —
KL(q‖p) in nats while the episode has a real frame at that time, the prior's mean std
after — and the "observe / imagine" buttons: play and step follow the recording (the
posterior on the real frames, ``Command("observe")``) or imagine under *control*. Taps and
pushes always imagine (and switch to imagine); past the recording observe switches to
imagine.

3D scene (ego frame of the step under the cursor: x forward, y left, z up, metres):
the decoded BEV as a textured plane on the ground, the ego as a box at the origin,
the timeline's ego path in magenta (warm-up = recorded poses, imagined steps = the
kinematic bicycle of the applied actions, see ``viewer.frames``) and the recorded
drive's path in green. The paths sit in world coordinates under one node, ``/world``,
moved by the inverse of the cursor's pose, so a scrub sends one transform.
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
from wmgen.viewer.app import PUSH_DEG, TAPS, Command, StepRecord, ViewerSession
from wmgen.viewer.decoder_menu import decoder_menu, pick_default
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
DREAM_MODES = ("observe", "imagine")  # the dream-meter's buttons
SETTLE_S = 0.25  # a client must stay connected this long after its GUI is sent to get an episode
STOP_S = 2.0  # stop(): the whole shutdown's budget (SIGTERM must exit within 3 s)
GRID_HALF_M, GRID_CELL_M = 40.0, 5.0  # the 3D ground grid: 80 m square, 5 m cells
SCENE_GAP_S = 0.03  # the 3D scene's batch follows the GUI's this much later (a window of its own)
# dream-meter gauge: KL per state dimension on a log scale from KL_LOW (observing: ~0.25 nats
# on small-wm and small-bev-wm) to KL_HIGH (a push: 1.5 and 3.5); the prior's std linearly up
# to 1 (a unit Gaussian: the prior knows nothing)
KL_LOW, KL_HIGH = 0.2, 3.0
METER_COLOURS = ((0.34, "green"), (0.67, "yellow"), (1.01, "red"))  # gauge fraction -> colour


@dataclass(frozen=True)
class ViewConfig:
    checkpoint: str = "checkpoints/small-bev-wm"
    # the decoder shown first: "joint", or a decoder name (the menu's first of it); None = the
    # menu's first (a given or shipped decoder when there is one, else the joint one)
    decoder: str | None = None
    decoder_checkpoints: tuple[str, ...] = ()  # `wmgen train-decoder` folders: each joins the menu
    shipped_decoders: bool = True  # the menu lists the decoders shipped for the checkpoint too
    data: str | None = None  # dataset for recorded episodes; None = fresh drives only
    host: str = "127.0.0.1"
    port: int = 8080  # 0 = any free port (tests)
    export_dir: str = "out/viewer-exports"  # under out/, which .gitignore covers
    max_clients: int = 8  # tabs served at once; more get a "viewer full" note and no episode
    warmup: int = 4  # real frames the posterior filters before imagination starts
    fresh_frames: int = 60  # real frames driven for a fresh episode (compared while they last)
    fps: float = 10.0  # imagined steps per second while playing
    image_height: int = 160  # px of each GUI tile
    jpeg_quality: int = 80

    def __post_init__(self) -> None:
        folders = self.decoder_checkpoints
        if isinstance(folders, (str, Path)):  # one folder given bare
            folders = (folders,)
        object.__setattr__(self, "decoder_checkpoints", tuple(str(f) for f in folders))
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
        from wmgen.studio.episodes import recorded_drives

        self.cfg = cfg
        self.model, self.meta = load_world_model(cfg.checkpoint)
        if self.model.cfg.mode == "bc":
            raise WmgenError(
                f"{cfg.checkpoint}: a behaviour-cloning checkpoint (mode bc) has no prior, so it "
                "cannot "
                "imagine; give a world-model run (mode wm), e.g. --checkpoint checkpoints/small-bev-wm"
            )
        self.menu = decoder_menu(
            self.model, cfg.checkpoint, cfg.decoder_checkpoints, cfg.shipped_decoders
        )
        self.decoders = {c.label: c.decoder for c in self.menu}  # dropdown label -> decoder
        self.titles = {c.label: c.title for c in self.menu}  # dropdown label -> picture title
        self.default_decoder = pick_default(self.menu, cfg.decoder).label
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
            owner.model,
            owner.decoders,
            owner.meta.get("sensors"),
            owner.cfg.warmup,
            titles=owner.titles,
        )
        self.session.set_decoder(owner.default_decoder)
        self.jobs: queue.Queue = queue.Queue()
        self.playing = False
        self.dream = "imagine"  # what play and step do: "observe" (the recording) or "imagine"
        self.note = ""  # a one-off line for the status (e.g. why observe switched to imagine)
        self.last_export = ""
        self.frames_sent = 0  # for tests and the benchmark
        self._scene_dirty = False
        self._scene_frame = None  # the colourised decoded BEV the scene shows next
        self._next_tick = 0.0  # time.monotonic() of the next play step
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
        self.gui_meter_md = gui.add_markdown("**dream-meter**")
        self.gui_meter = gui.add_progress_bar(0.0, color="green")
        self.gui_dream = gui.add_button_group(
            "observe / imagine",
            DREAM_MODES,
            hint="what play and step do from here: follow the recording's real frames "
            "(posterior) or imagine (prior)",
        )
        blank = np.zeros((self.cfg.image_height, 2 * self.cfg.image_height, 3), np.uint8)
        q = self.cfg.jpeg_quality
        self.gui_camera = gui.add_image(blank, label="camera", format="jpeg", jpeg_quality=q)
        self.gui_bev = gui.add_image(blank, label="BEV", format="jpeg", jpeg_quality=q)
        # the range scan the state holds, out to the grid's reach (models with a scan head)
        self.gui_scan = gui.add_image(blank, label="range scan", format="jpeg", jpeg_quality=q)
        self.gui_scan.visible = self.session.has_scan
        self.gui_truth = gui.add_checkbox(
            "truth (simulator)",
            False,
            hint="show what the simulator does under the same applied actions (fresh episodes)",
        )
        self.gui_scene = gui.add_checkbox(
            "3D scene",
            True,
            hint="draw the 3D view; off, only the pictures and the status update (the fastest)",
        )
        with gui.add_folder("Drive"):
            self.gui_control = gui.add_dropdown(
                "control",
                CONTROL_MODES,
                initial_value="policy",
                hint="what Play and Step apply when imagining: the policy or the sliders",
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
        labels = tuple(o.decoders)
        with gui.add_folder("Decoder"):
            self.gui_decoder = gui.add_dropdown(
                "decoder",
                labels,
                initial_value=o.default_decoder,
                hint="the decoder that renders the latents (A/B: the left one)",
            )
            self.gui_decoder_md = gui.add_markdown("")
            self.gui_ab = gui.add_checkbox(
                "A/B: two decoders",
                False,
                visible=len(labels) > 1,
                hint="the same rollout through two decoders, side by side",
            )
            self.gui_decoder_b = gui.add_dropdown(
                "decoder B", labels, initial_value=_other(labels, o.default_decoder), visible=False
            )
            temporal = any(d.takes_steps for d in o.decoders.values())
            self.gui_dsteps = gui.add_slider("diffusion steps", 1, 50, 1, 4, visible=temporal)
        with gui.add_folder("Episode"):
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
        with gui.add_folder("Export"):
            self.gui_export = gui.add_button_group("export rollout", list(EXPORT_SUFFIXES))
            self.gui_export_md = gui.add_markdown(
                f"files go to `{Path(self.cfg.export_dir).resolve()}`"
            )
        self._wire()
        bev_cfg = _bev_config(o.meta.get("sensors"), o.model.cfg.bev_size)
        self.scene = SceneView(self.client.scene, bev_cfg)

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

        def dream(e) -> None:  # likewise: only a known mode passes
            if e.target.value in DREAM_MODES:
                put(("dream", e.target.value))

        self.gui_export.on_click(export)
        self.gui_dream.on_click(dream)
        self.gui_decoder.on_update(lambda _: put(("decoder", None)))
        self.gui_decoder_b.on_update(lambda _: put(("redraw", None)))
        self.gui_dsteps.on_update(lambda _: put(("decoder", None)))
        self.gui_ab.on_update(lambda _: put(("ab", None)))
        self.gui_truth.on_update(lambda _: put(("redraw", None)))
        self.gui_scene.on_update(lambda _: put(("scene", None)))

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

    def _busy(self) -> bool:
        return self.playing or bool(self.session.state.pending)

    def _next_job(self, timeout: float | None = None):
        """The next job: a queued one, else a play tick once it is due, else None after
        ``timeout`` (default: until the tick, or 0.5 s when not playing)."""
        wait = max(0.0, self._next_tick - time.monotonic()) if self._busy() else 0.5
        try:
            return self.jobs.get(timeout=wait if timeout is None else min(timeout, wait))
        except queue.Empty:
            if self._busy() and time.monotonic() >= self._next_tick:
                self._next_tick = time.monotonic() + 1.0 / self.cfg.fps
                return ("tick", None)
            return None

    def _loop(self) -> None:
        job = None
        while self.running:
            job = job or self._next_job()
            if job is None:
                continue
            try:
                if not self._do_all(job):
                    return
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
            job = None
            if self._scene_dirty and self.running:
                # the scene goes in a batch of its own, after the GUI's; a person's job arriving
                # first supersedes it (its own frame brings the scene up to date)
                try:
                    job = self.jobs.get(timeout=SCENE_GAP_S)
                except queue.Empty:
                    self._send_scene()

    def _do_all(self, job) -> bool:
        """Do ``job``, then every job queued behind it, before one frame is drawn (a newer
        step supersedes an older pending frame). False when a "quit" came."""
        while job is not None:
            if job[0] == "quit":
                return False
            self._do(*job)
            try:
                job = self.jobs.get_nowait()
            except queue.Empty:
                job = None
        return True

    def _manual(self, label: str) -> Command:
        return Command(
            "manual", float(self.gui_steer.value), float(self.gui_accel.value), label=label
        )

    def _control(self, what: str) -> Command:
        """The command of a play or step: the recording's next frame in observe mode (while it
        has one), else the policy or the sliders."""
        s = self.session
        if self.dream == "observe":
            if s.can_observe():
                return Command("observe", label=f"{what}: observe")
            self.dream = "imagine"
            self.note = (
                f"the recording ends at t = {s.state.episode.frames - 1}: nothing more to "
                "observe, imagining from here"
            )
        if self.gui_control.value == "policy":
            return Command("policy", label=f"{what}: policy")
        return self._manual(f"{what}: sliders")

    def _do(self, kind: str, arg) -> None:
        s = self.session
        if kind == "start":
            self.playing, self.dream = False, "imagine"
            self.gui_play.label = "▶ play"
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
            s.step(self._control("▶ play"))
        elif kind == "step":
            s.step(self._control("step"))
        elif kind == "tap":
            steer, accel = TAPS[arg]
            self.dream = "imagine"  # steering is imagined: the recording cannot follow it
            label = next(k for k, v in TAP_LABELS.items() if v == arg)
            s.step(Command("manual", steer, accel, label=label))
        elif kind == "push":
            self.dream = "imagine"
            s.queue_push(arg)
            s.step()  # the first push step now; the rest play out at the tick rate
            self._next_tick = time.monotonic() + 1.0 / self.cfg.fps
        elif kind == "play":
            self.playing = not self.playing
            self.gui_play.label = "⏸ pause" if self.playing else "▶ play"
            self._next_tick = time.monotonic()
        elif kind == "dream":  # arg: one of DREAM_MODES, checked in _wire
            if arg == "observe" and not s.can_observe():
                self.note = (
                    f"nothing to observe after t = {s.current.t}: the recording ends at "
                    f"t = {s.state.episode.frames - 1}"
                )
            else:
                self.dream = arg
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
        elif kind == "redraw":
            pass  # a checkbox or the B decoder changed: the frame is drawn again below
        elif kind == "ab":
            self.gui_decoder_b.visible = bool(self.gui_ab.value)
        elif kind == "scene":
            self.scene.show(bool(self.gui_scene.value))
        elif kind == "set_decoder":  # from code (benchmark, tests): select a decoder by label
            self.gui_decoder.value = arg
            s.set_decoder(arg, self._steps_for(arg))
        elif kind == "decoder":
            name = self.gui_decoder.value
            s.set_decoder(name, self._steps_for(name))
        elif kind == "export":  # arg: one of EXPORT_SUFFIXES, checked in _wire
            from wmgen.viewer.export import export_timeline

            meta = {
                "checkpoint": str(self.owner.meta.get("path")),
                # the decoders' folders, for the episode bundle written beside the export
                "decoders": {c.label: c.folder and str(c.folder) for c in self.owner.menu},
            }
            path = export_timeline(s, self.cfg.export_dir, arg, meta)
            self.last_export = str(path)
            self.gui_export_md.content = f"wrote `{self.last_export}`"

    def _steps_for(self, name: str) -> int | None:
        """The diffusion-steps slider for a decoder that samples (clamped: a raw client may
        send any number), None for the others."""
        if name not in self.owner.decoders:
            raise ValueError(f"unknown decoder {name!r}")
        if not self.owner.decoders[name].takes_steps:
            return None
        return min(max(int(self.gui_dsteps.value), 1), 50)

    # ------------------------------------------------------------------ drawing

    def shown_decoders(self) -> list[str]:
        """The decoders the pictures show: the chosen one, and in A/B mode decoder B."""
        shown = [self.session.state.decoder]
        b = self.gui_decoder_b.value
        if self.gui_ab.value and b in self.owner.decoders and b not in shown:
            shown.append(b)
        return shown

    def _render(self) -> None:
        s, h = self.session, self.cfg.image_height
        if s.state.episode is None:
            return
        st, rec = s.state, s.current
        show_truth = bool(self.gui_truth.value)
        shown = self.shown_decoders()
        frames = [
            s.frame(truth=show_truth and k == 0, decoder=name) for k, name in enumerate(shown)
        ]
        f = frames[0]
        imagined, _ = s.path()
        bev_cfg = self.scene.bev_cfg
        cams, bevs = [], []
        for name, fk in zip(shown, frames):
            speed, title = _ms_text(s.ms_per_frame(name)), s.titles[name]
            cams.append((fk["decoded_rgb"], ["decoded camera", title, speed]))
            dec_bev = fr.draw_path(
                fr.upscale_nearest(fk["decoded_bev"], 4), bev_cfg, imagined, colour=(255, 0, 255)
            )
            bevs.append((dec_bev, ["decoded BEV", title, speed]))
        truth_cam = truth_bev = None
        truth_line = ""
        if show_truth and s.has_truth:
            truth_cam, truth_bev = f["truth_rgb"], f["truth_bev"]
            truth_line = f"\n\ntruth (simulator): {readout(s.truth_agreement(), s.truth())}"
        elif show_truth:
            truth_cam = truth_bev = "no simulator"
            truth_line = f"\n\n{UNAVAILABLE}"
        cam = fr.tile_row(f["real_rgb"], cams, h, "camera", truth_cam)
        bev = fr.tile_row(f["real_bev"], bevs, h, "BEV", truth_bev)
        scan = None
        if s.has_scan:
            sc = s.scan()
            scan = fr.tile_row(sc["real_scan"], [(sc["decoded_scan"], ["decoded range scan", "from the state",
                                                                       "red closing, blue opening"])],
                               2 * h, "range scan")
        meter, value, colour = dream_meter(rec, self.dream, st.episode.frames)
        note, self.note = self.note, ""
        status = status_text(s, self.playing) + truth_line
        if note:
            status += f"\n\n*{note}*"
        shown_md = " · ".join(f"**{n}** ({_ms_text(s.ms_per_frame(n))})" for n in shown)
        with self.client.atomic():  # GUI messages only: the page shows them without a 3D frame
            self.gui_camera.image = cam
            self.gui_bev.image = bev
            if scan is not None:
                self.gui_scan.image = scan
            self.gui_status.content = status
            self.gui_meter_md.content = meter
            self.gui_meter.value = value
            self.gui_meter.color = colour
            self.gui_decoder_md.content = f"shown: {shown_md}"
            self.gui_scrub.max = max(1, len(st.steps) - 1)
            self.gui_scrub.value = st.cursor
        self.client.flush()
        self.frames_sent += 1
        if self.scene.visible:
            self._scene_frame = f["decoded_bev"]
            self._scene_dirty = True

    def _send_scene(self) -> None:
        """The 3D scene of the step under the cursor, in a batch after the GUI's."""
        self._scene_dirty = False
        s = self.session
        if s.state.episode is None or not self.scene.visible:
            return
        with self.client.atomic():
            self.scene.update(s, self._scene_frame)
        self.client.flush()


def _other(labels: tuple[str, ...], first: str) -> str:
    """The B decoder's first value: the joint one (the menu's last) unless it is ``first``."""
    return next((lb for lb in reversed(labels) if lb != first), first)


def _ms_text(ms: float | None) -> str:
    return "—" if ms is None else f"{ms:.0f} ms/frame"


def _deg(steer: float) -> str:
    """A steering action in [-1, 1] as a signed front-wheel angle (+ = left), never "-0°"."""
    deg = round(float(steer) * 45.0)
    return f"{deg:+d}°" if deg else "0°"


def _action(a) -> str:
    return "—" if a is None else f"steering {_deg(a[0])}, accel {float(a[1]):+.2f}"


def asked_text(rec: StepRecord) -> str:
    """What the person asked for that produced step ``rec``."""
    c = rec.command
    if c is None:
        return "— (warm-up: the recorded drive)"
    label = c.label or c.kind
    if c.kind == "manual":
        return f"{label} (steering {_deg(c.steer_deg / 45.0)}, accel {c.accel:+.2f})"
    if c.kind == "observe":
        return f"{label} (the recorded drive's action, the real frame)"
    return label


def status_text(s: ViewerSession, playing: bool) -> str:
    """The status markdown: the step, what was asked, applied and what the policy would do
    (for the step into the cursor), the model's readouts, the episode."""
    st, rec = s.state, s.current
    prev = st.steps[st.cursor - 1] if st.cursor > 0 else None
    what = {
        "real": "real frame (posterior)",
        "imagined": "imagined (prior)",
        "observed": "observed (posterior on the real frame)",
    }[rec.kind]
    kl = "—" if math.isnan(rec.kl) else f"{rec.kl:.2f} nats"
    into = f"step {st.cursor - 1} → {st.cursor}" if prev is not None else "the first frame"
    return (
        f"**step {st.cursor}** / {len(st.steps) - 1} · t = {rec.t} · {what}"
        f"{' · ▶ playing' if playing else ''}\n\n"
        f"{into}: **asked** {asked_text(rec)} · "
        f"**applied** {_action(None if prev is None else prev.applied)} · "
        f"**policy would** {_action(None if prev is None else prev.policy_action)}\n\n"
        f"next: **policy** {_action(rec.policy_action)} · prior std {rec.prior_std:.3f} · "
        f"KL(q‖p) {kl} · speed {rec.speed:.1f} m/s\n\n"
        f"episode `{st.episode.source}` ({st.episode.frames} real frames, warm-up {st.warmup})"
        f" · branches kept {len(st.branches)}"
    )


def dream_meter(rec: StepRecord, dream: str, frames: int) -> tuple[str, float, str]:
    """(markdown, gauge value 0-100, colour): how far imagination has drifted from observation
    at step ``rec`` — KL(q‖p) while the episode has a real frame at its time, else the prior's
    mean std."""
    if not math.isnan(rec.kl):
        per_dim = rec.kl / rec.state.shape[-1]  # nats per state dimension: comparable across models
        x = math.log(max(per_dim, KL_LOW) / KL_LOW) / math.log(KL_HIGH / KL_LOW)
        text = (
            f"**dream-meter** · KL(q‖p) **{rec.kl:.1f} nats** ({per_dim:.2f} per state dim): "
            f"the real frame at t = {rec.t} against what the prior expected"
        )
    else:
        x = rec.prior_std
        text = (
            f"**dream-meter** · prior std **{rec.prior_std:.3f}**: no real frame after "
            f"t = {frames - 1}, the prior's own spread"
        )
    x = min(max(x, 0.0), 1.0)
    colour = next(c for limit, c in METER_COLOURS if x < limit)
    mode = {
        "observe": "play and step follow the recording (the posterior on its real frames)",
        "imagine": "play and step imagine (the prior) under *control*",
    }[dream]
    return f"{text}\n\nmode **{dream}**: {mode}", 100.0 * x, colour


class SceneView:
    """The 3D scene of one tab, sent as changes: static nodes once, the recorded path once
    per episode, the timeline's path when it changed, the BEV texture and one transform per
    frame; ``show(False)`` hides it and stops the updates."""

    def __init__(self, scene, bev_cfg) -> None:
        self.sc, self.bev_cfg = scene, bev_cfg
        self.visible = True
        self.extent = bev_cfg.size * bev_cfg.resolution
        # the ground grid as plain lines: viser's shader grid costs ~150 ms a frame in software
        # WebGL at 1280×800 (a browser without a GPU), these ~5 ms
        self.grid = scene.add_line_segments(
            "/grid",
            _grid_segments(GRID_HALF_M, GRID_CELL_M),
            (200, 200, 200),
            thickness=1.0,
            thickness_units="screen",
        )
        self.ego = scene.add_box(
            "/ego", color=(255, 150, 40), dimensions=(5.0, 2.0, 1.5), position=(0, 0, 0.75)
        )
        self.world = scene.add_frame("/world", show_axes=False)  # world frame, seen from the ego
        self.bev = None  # the decoded BEV plane (ego frame)
        self.recorded = self.imagined = None  # path handles (world frame)
        self._episode = None  # the episode whose recorded path is drawn
        self._path_key = None  # the timeline the imagined path was drawn from

    def show(self, on: bool) -> None:
        self.visible = on
        for node in (self.grid, self.ego, self.world, self.bev):
            if node is not None:
                node.visible = on

    def update(self, s: ViewerSession, decoded_bev: np.ndarray) -> None:
        """Bring the scene to the cursor of ``s``; ``decoded_bev``: its colourised BEV (h, w, 3)."""
        st = s.state
        # viser lays an image's rows along its local -y: flip the rows, then turn the plane
        # by -90° about z, so that image up = ego forward (+x) and image right = ego right (-y)
        texture = np.ascontiguousarray(np.flipud(fr.upscale_nearest(decoded_bev, 4)))
        if self.bev is None:
            self.bev = self.sc.add_image(
                "/bev",
                texture,
                self.extent,
                self.extent,
                format="jpeg",
                position=((self.bev_cfg.ego_row - 0.5) * self.extent, 0.0, 0.0),
                wxyz=(math.sqrt(0.5), 0.0, 0.0, -math.sqrt(0.5)),
            )
        else:
            self.bev.image = texture
        if self._episode is not st.episode:
            self._episode = st.episode
            self.recorded = _polyline(
                self.sc,
                self.recorded,
                "/world/recorded",
                st.episode.ego_pose[:, :2],
                (60, 200, 90),
                0.2,
            )
        key = (id(st.steps), len(st.steps), st.steps[-1].uid)
        if key != self._path_key:
            self._path_key = key
            poses = np.stack([r.pose[:2] for r in st.steps])
            self.imagined = _polyline(
                self.sc, self.imagined, "/world/imagined", poses, (255, 0, 255), 0.35
            )
        x, y, yaw = (float(v) for v in s.current.pose)
        c, si = math.cos(yaw), math.sin(yaw)
        self.world.wxyz = (math.cos(yaw / 2), 0.0, 0.0, -math.sin(yaw / 2))  # rotate by -yaw
        self.world.position = (-(c * x + si * y), si * x - c * y, 0.0)  # -R(-yaw) (x, y)


def _grid_segments(half: float, cell: float) -> np.ndarray:
    """A square ground grid, ``half`` metres each way, as line segments (N, 2, 3) [m] just
    below the ground."""
    ticks = np.arange(-half, half + 1e-6, cell)
    along_x = [((-half, v), (half, v)) for v in ticks]
    along_y = [((v, -half), (v, half)) for v in ticks]
    xy = np.array(along_x + along_y, np.float32)  # (N, 2, 2)
    return np.concatenate([xy, np.full((*xy.shape[:2], 1), -0.02, np.float32)], axis=2)


def _bev_config(sensors: dict | None, size: int):
    from wmgen.sim.config import BEVConfig, SensorConfig

    if sensors:
        return SensorConfig.from_dict(sensors).bev
    return BEVConfig(size=size)


def _polyline(scene, handle, name: str, xy: np.ndarray, colour, thickness: float):
    """A path (N, 2) [m] as line segments at 0.1 m height: the handle's points updated, or
    the node made when there is none yet; returns the handle."""
    if len(xy) < 2:
        xy = np.concatenate([xy, xy])[:2] if len(xy) else np.zeros((2, 2))  # a point: a dot
    pts = np.concatenate([xy, np.full((len(xy), 1), 0.1)], axis=1).astype(np.float32)  # (N, 3)
    segments = np.stack([pts[:-1], pts[1:]], axis=1)  # (N-1, 2, 3)
    if handle is None:
        return scene.add_line_segments(name, segments, colour, thickness=thickness)
    handle.points = segments
    return handle
