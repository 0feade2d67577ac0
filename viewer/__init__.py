"""wmgen.viewer: the ``wmgen view`` browser app (docs/viewer.md).

``app`` — ``ViewerSession``: one person's episode, imagined future and timeline, no browser;
``server`` — ``ViewerServer``: the viser server, one ``ClientApp`` (GUI, 3D scene, worker
thread) per browser tab; ``decoder_menu`` — the decoders it offers (given, shipped, joint); ``guard`` — the Host/Origin/token check in front of it; ``export`` —
video and rerun exports (from the browser under a name the server picks); ``truth`` — the
simulator beside the imagination (fresh episodes); ``frames`` — tiles, the kinematic ego
path. Nothing heavy is imported here.
"""
