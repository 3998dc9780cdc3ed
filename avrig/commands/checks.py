"""Checks of the paths an operator gives, made before a command starts its work.

Each returns the path when it is what the command reads, or raises ``InputError`` that
names the option, what is wrong and what to do, so a typo fails in the first second and
not after minutes of work (or as a traceback from deep inside a reader).
"""

from __future__ import annotations

from pathlib import Path

from capture.errors import InputError


def existing_file(path: Path, what: str, *, hint: str) -> Path:
    """``path`` is a file with something in it.

    Raises:
        InputError: missing, a folder, or empty.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {p} does not exist", hint=hint)
    if p.is_dir():
        raise InputError(f"{what} {p} is a folder, not a file", hint=hint)
    if p.stat().st_size == 0:
        raise InputError(f"{what} {p} is empty", hint=hint)
    return p


def take_file(path: Path) -> Path:
    """A take (``.mcap``) to read; its content is checked by the session reader.

    Raises:
        InputError: see :func:`existing_file`.
    """
    return existing_file(
        path, "take", hint="Give the path of a .mcap take recorded by `avrig record`."
    )


def existing_dir(path: Path, what: str, *, hint: str) -> Path:
    """``path`` is a folder.

    Raises:
        InputError: missing, or a file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {p} does not exist", hint=hint)
    if not p.is_dir():
        raise InputError(f"{what} {p} is a file, not a folder", hint=hint)
    return p


def output_dir(path: Path, what: str) -> Path:
    """A folder to write into: it may be new, but must not be a file.

    Raises:
        InputError: it is a file.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(
            f"{what} {p} is a file, not a folder", hint="Give a folder (new or existing)."
        )
    return p


def output_file(path: Path, what: str) -> Path:
    """A file to write: not a folder, and its folder exists.

    Raises:
        InputError: a folder, or its parent folder is missing.
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{what} {p} is a folder", hint="Give a file name to write.")
    if not p.parent.is_dir():
        raise InputError(
            f"the folder of {what} {p} does not exist", hint=f"Create it: mkdir -p {p.parent}"
        )
    return p


def readable_take(path: Path) -> Path:
    """A take the session reader opens (its header, chunks and metadata scan), checked now
    so that a command fails before its progress bars and workers start.

    Raises:
        InputError: see :func:`take_file`. SessionFormatError: not an avrig take.
    """
    import warnings

    from sync.session_reader import SessionReader, SessionTruncatedWarning

    take_file(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SessionTruncatedWarning)
        SessionReader(path).close()
    return Path(path)


def rig_file(path: Path) -> Path:
    """A rig file (``rig.npz`` from ``avrig enroll``) that loads.

    Raises:
        InputError: missing, a folder, empty, or not a rig file.
    """
    import zipfile

    from fitting.rig import FaceRig

    hint = "Give the rig.npz that `avrig enroll` wrote, or --rig generic."
    existing_file(path, "rig", hint=hint)
    try:
        FaceRig.load(path)
    except (ValueError, KeyError, EOFError, OSError, zipfile.BadZipFile) as e:
        raise InputError(f"rig {path} is not a rig file ({type(e).__name__})", hint=hint) from None
    return Path(path)


def landmark_choice(landmarks: str, landmarker: Path | None) -> tuple[str, str]:
    """Which landmark source ``avrig label`` will use, and why, in words for the operator:
    ``("mediapipe" | "none", reason)``. With ``auto`` a missing MediaPipe (package or model
    file) is not an error, but the reason says so and how to get it.

    Raises:
        LandmarkError, MissingBackend: ``--landmarks mediapipe`` and MediaPipe is not usable.
    """
    from capture.errors import AvrigError

    if landmarks == "none":
        return "none", "landmarks: none (--landmarks none): labelling from depth alone."
    try:
        import importlib.util

        from capture.errors import MissingBackend
        from fitting.landmarks import find_face_landmarker

        model = find_face_landmarker(landmarker)
        if importlib.util.find_spec("mediapipe") is None:
            raise MissingBackend(
                "mediapipe",
                hint="pip install --no-deps 'mediapipe>=1.2,<2' && pip install 'avrig[mediapipe]'",
            )
    except AvrigError as e:
        if landmarks == "mediapipe":
            raise
        return "none", (
            f"landmarks: none (--landmarks auto, and MediaPipe is not usable: {e.message}) "
            f"labelling from depth alone. For MediaPipe landmarks: {e.hint}"
        )
    return "mediapipe", f"landmarks: MediaPipe Face Landmarker ({model}, --landmarks {landmarks})."
