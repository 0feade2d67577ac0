"""The viewer's decoder menu: every decoder that can render a world model's latents, best first.

``decoder_menu(model, checkpoint, given)`` lists, in this order and each folder once:

1. the decoder folders given on the command line (``--decoder-checkpoint``, repeatable), in
   the order given;
2. the decoders shipped for the world model (``wmgen.studio.decoding.shipped_decoders``: its
   ``decoders.json``, else sibling folders that record this world model), best first;
3. the decoder trained jointly with the model (``JOINT_LABEL``).

Each entry is a ``MenuEntry``: the dropdown label (the decoder's name and folder), a short
title for picture headers, and the decoder, loaded by ``wmgen.studio.decoding.resolve_decoder``
(checked against the world model). ``pick_default(menu, name)`` chooses the one shown first:
the first entry by default (a given or shipped decoder when there is one, else the joint one),
``"joint"``, or the first entry of a decoder name.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from wmgen.errors import WmgenError

JOINT_LABEL = "joint (trained with the model)"
JOINT = "joint"  # --decoder value that picks the jointly trained decoder


@dataclass(frozen=True)
class MenuEntry:
    """One entry of the decoder dropdown."""

    label: str  # the dropdown's text: "<name> · <folder>", or JOINT_LABEL
    title: str  # short, for picture headers: the folder's name, or "joint"
    name: str  # the registered decoder name ("stylegan", "diffusion")
    decoder: object  # wmgen.decoders.base.Decoder, eval mode
    folder: Path | None  # None: the decoder trained with the model


def _shown_path(path: Path) -> str:
    """``path`` relative to the working directory when inside it, else absolute."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path.resolve())


def _short_title(name: str, folder: Path) -> str:
    """The folder's name (its run's name too for a step_* folder), prefixed with the decoder's
    name unless the folder's name already says it."""
    title = (
        f"{folder.parent.name}/{folder.name}" if folder.name.startswith("step_") else folder.name
    )
    return title if name in title else f"{name} {title}"


def load_entry(model, folder, checkpoint) -> MenuEntry:
    """The decoder in ``folder`` (a decoder folder or a ``wmgen train-decoder`` run), checked to
    fit ``model`` and, when it records one, to have been trained on world model ``checkpoint``."""
    from wmgen.decoders.pretrained import read_decoder_folder

    from wmgen.studio.decoding import resolve_decoder

    path = Path(folder)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: decoder folder does not exist (--decoder-checkpoint)")
    found = read_decoder_folder(path)  # resolves a run to its latest step
    name = found.meta["name"]
    decoder = resolve_decoder(model, name, found.path, model_checkpoint=checkpoint)
    return MenuEntry(
        label=f"{name} · {_shown_path(found.path)}",
        title=_short_title(name, found.path),
        name=name,
        decoder=decoder,
        folder=found.path.resolve(),
    )


def decoder_menu(
    model, checkpoint, given: Sequence[str | os.PathLike] = (), shipped: bool = True
) -> list[MenuEntry]:
    """The menu described in the module docstring (``shipped=False`` leaves step 2 out)."""
    from wmgen.studio.decoding import resolve_decoder, shipped_decoders

    menu: list[MenuEntry] = []
    seen: set[Path] = set()

    def add(choice: MenuEntry) -> None:
        if choice.folder not in seen:  # one folder given twice, or given and shipped: once
            seen.add(choice.folder)
            menu.append(choice)

    for folder in given:
        add(load_entry(model, folder, checkpoint))
    if shipped:
        for folder in shipped_decoders(checkpoint):
            if folder.resolve() not in seen:
                add(load_entry(model, folder, checkpoint))
    own = model.cfg.decoder
    joint = resolve_decoder(model, own)
    menu.append(MenuEntry(JOINT_LABEL, JOINT, own, joint, None))
    return menu


def pick_default(menu: Sequence[MenuEntry], name: str | None = None) -> MenuEntry:
    """The entry shown first: the first of ``menu`` (``name`` None), the joint one (``"joint"``),
    or the first entry whose decoder is called ``name``."""
    if name is None:
        return menu[0]
    if name == JOINT:
        return next(c for c in menu if c.folder is None)
    for choice in menu:
        if choice.name == name:
            return choice
    from wmgen.studio.decoding import registered_decoders

    names = sorted({JOINT, *(c.name for c in menu)})
    if name not in registered_decoders():
        raise WmgenError(
            f"unknown decoder {name!r}; this viewer's menu has: {', '.join(names)} (registered "
            f"decoders: {', '.join(registered_decoders())})"
        )
    raise WmgenError(
        f"--decoder {name}: no {name!r} decoder in this viewer's menu (it has: {', '.join(names)}); "
        f"give its folder with --decoder-checkpoint DIR (`wmgen train-decoder --decoder {name}` "
        "writes one)"
    )
