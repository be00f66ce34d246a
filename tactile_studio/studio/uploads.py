"""Goal uploads: checked before decoding, shown with progress, and never a goal by themselves.

An upload passes :func:`tactile_studio.control.goals.decode_goal_image` (the goal store's check:
:func:`tactile_studio.imageio.decode_image` with the upload caps, the size in bytes, then the
pixel size from the header, both before anything is decoded; grayscale and transparent
images refused), is resized to the sensor's frame size, and is compared with the sensor's
no-contact frame: an image that differs from it almost everywhere (noise, a photo of
something else) is marked as suspect. The Goals panel shows the result and saves it as a
goal only when the user presses *Use as goal*.

:func:`watch_upload_starts` hears the browser announce an upload's size before its bytes
arrive, so a file over the cap is refused at once and the others show their progress.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from tactile_studio import imageio
from tactile_studio.control.goals import MAX_UPLOAD_BYTES, decode_goal_image  # the store's caps and check
from tactile_studio.errors import RecordingError
from tactile_studio.rig import to_model_image

log = logging.getLogger(__name__)

UNLIKE_FRAME_FRACTION = 0.6  # an upload differing from the no-contact frame over more of its area is suspect
CHANGED_LEVELS = 25.0  # a model pixel this far (max channel, 0-255) from the background counts as changed


def changed_fraction(frame: np.ndarray, background: np.ndarray) -> float:
    """The share of the image (at the model size) that differs from the no-contact frame by more
    than ``CHANGED_LEVELS``: a contact changes a patch of it, noise or a photo of anything else nearly all."""
    a = to_model_image(frame).astype(np.float32)
    b = to_model_image(background).astype(np.float32)
    return float(np.mean(np.abs(a - b).max(axis=2) > CHANGED_LEVELS))


@dataclass(frozen=True)
class PendingUpload:
    """An uploaded image that passed the checks, shown for the user to accept or discard."""

    frame: np.ndarray  # RGB uint8 at the sensor's native size
    filename: str
    size_bytes: int
    notes: tuple[str, ...]  # what was changed or looks wrong (resized, unlike this sensor's frames)
    suspect: bool  # it does not look like a frame of this sensor


def inspect_upload(content: bytes, filename: str, native_size: tuple[int, int], background: np.ndarray | None,
                   progress=lambda fraction, text: None) -> PendingUpload:
    """Check, decode and size an upload, reporting each stage; nothing is saved.

    The size in bytes and in pixels is checked before anything is decoded
    (:func:`decode_goal_image`); ``progress(fraction, text)`` hears each stage.

    Raises:
        RecordingError: refused (too large, not an image, grayscale, transparent, corrupt).
    """
    mb = len(content) / 2**20
    progress(0.2, f"checking {filename} ({mb:.1f} MB)")
    header = None
    if 0 < len(content) <= MAX_UPLOAD_BYTES:
        try:
            header = imageio.read_header(content, repr(filename))
        except RecordingError:
            pass  # decode_goal_image says what is wrong
    if header is not None and header.width:
        progress(0.4, f"decoding {filename}: {header.width}x{header.height} px")
    frame, notes = decode_goal_image(content, filename, native_size)
    progress(0.8, "comparing it with this sensor's no-contact frame")
    suspect = False
    if background is not None and background.shape == frame.shape:
        share = changed_fraction(frame, background)
        suspect = share > UNLIKE_FRAME_FRACTION
        if suspect:
            notes.append(f"it differs from this sensor's no-contact frame over {100 * share:.0f} % of its area "
                         f"(a contact changes a patch): it may not be a tactile frame of this sensor")
    return PendingUpload(frame=frame, filename=filename, size_bytes=len(content), notes=tuple(notes), suspect=suspect)


def watch_upload_starts(gui, button, on_start, on_progress) -> None:
    """Hear about an upload as it begins, not only once every byte has arrived.

    viser calls ``on_upload`` only when the whole file is in memory. The browser announces the
    file's size first (a ``FileTransferStartUpload`` message), so a file over the cap is refused
    at once (``on_start`` returns False: viser's buffer for it is dropped, so the parts that
    follow are discarded rather than kept), and each received part moves the progress bar.
    This reads two viser 1.1 internals (the message handler registry and the transfer table);
    if they change, uploads still work and are still checked, only later.
    """
    try:
        from viser import _messages

        registry = gui._websock_interface
        transfers = gui._current_file_upload_states
        button_id = button._impl.uuid
    except (ImportError, AttributeError):
        log.warning("viser internals changed: uploads are checked only once received")
        return

    def started(client_id, message) -> None:
        if message.source_component_uuid != button_id:
            return
        if not on_start(message.filename, int(message.size_bytes)):
            transfers.pop(message.transfer_uuid, None)  # viser ignores parts of a transfer it does not know

    def part(client_id, message) -> None:
        if message.source_component_uuid != button_id:
            return
        entry = transfers.get(message.transfer_uuid)  # gone once complete (on_upload takes over)
        if entry is not None:
            on_progress(entry["filename"], int(entry["transferred_bytes"]), int(entry["total_bytes"]))

    registry.register_handler(_messages.FileTransferStartUpload, started)
    registry.register_handler(_messages.FileTransferPart, part)
