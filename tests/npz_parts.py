"""Helpers of the stored-file tests: take a model file apart and put it back together."""

import io
import json
import zipfile

import numpy as np

from facecast.aam.io import MANIFEST


def members(path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as zf:
        return {i.filename: zf.read(i.filename) for i in zf.infolist()}


def rewrite(path, parts: dict[str, bytes]) -> None:
    path.unlink()
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in parts.items():
            zf.writestr(name, data)


def manifest_of(path) -> dict:
    with np.load(path) as npz:
        return json.loads(npz[MANIFEST].tobytes().decode())


def npy(arr, allow_pickle=False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=allow_pickle)
    return buf.getvalue()
