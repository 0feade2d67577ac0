"""The studio core: real episodes, imagination, decoders, rendering and quality metrics.

Modules (import them directly; this package imports nothing heavy on its own):

* ``episodes`` — ``RealEpisode``, ``load_recorded``, ``drive_fresh``, ``model_batch``;
* ``imagine`` — ``warm_up``, action scripts (``parse_action_script``), ``imagine``;
* ``decoding`` — ``resolve_decoder``, ``decode_latents``;
* ``render`` — ``frame_panel``, ``grid``, ``write_video``, ``write_png``;
* ``quality`` — ``psnr``, ``ssim``, ``bev_iou``, ``temporal_consistency``, ``sharpness``;
* ``decode`` — the library function behind ``wmgen decode``.
"""
