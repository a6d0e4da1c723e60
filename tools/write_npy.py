#!/usr/bin/env python3
"""Writes .npy files with NumPy itself, from a JSON description (used by the test suite to make
RH20T-shaped fixtures that NumPy 1.x or 2.x wrote, not our own writer).

Usage: write_npy.py SPEC.json

SPEC is a list of {"path": str, "value": V, "plain": bool}. With "plain", V must describe an
ndarray and is saved as a plain (non-pickled) array, as RH20T's calib/<ts>/tcp.npy is; otherwise V
is saved the way RH20T saves dicts and lists: a 0-d object array whose payload is a pickle
(`np.save(path, obj, allow_pickle=True)`).

V encodes Python and NumPy values in JSON:
  null, bool, int, float, str, list           -> themselves
  {"$dict": [[K, V], ...]}                    -> dict (keys may be ints, as in gripper.npy)
  {"$nd": [flat values], "dtype": "float64", "shape": [..]}  -> numpy.ndarray (null = NaN)
  {"$np": "int64", "v": 5}                    -> numpy scalar
  {"$float": "nan"}                           -> float('nan')
  {"$tuple": [...]}                           -> tuple
"""
import json
import sys

import numpy as np


def decode(v):
    if isinstance(v, list):
        return [decode(x) for x in v]
    if isinstance(v, dict):
        if "$dict" in v:
            return {decode(k): decode(x) for k, x in v["$dict"]}
        if "$nd" in v:
            flat = [float("nan") if x is None else x for x in v["$nd"]]
            return np.array(flat, dtype=v["dtype"]).reshape(v["shape"])
        if "$np" in v:
            return np.dtype(v["$np"]).type(v["v"])
        if "$float" in v:
            return float(v["$float"])
        if "$tuple" in v:
            return tuple(decode(x) for x in v["$tuple"])
        raise ValueError(f"unknown encoding {sorted(v)}")
    return v


def main():
    with open(sys.argv[1]) as f:
        spec = json.load(f)
    for item in spec:
        value = decode(item["value"])
        if item.get("plain"):
            np.save(item["path"], np.asarray(value), allow_pickle=False)
        else:
            holder = np.empty((), dtype=object)
            holder[()] = value
            np.save(item["path"], holder, allow_pickle=True)
    print(np.__version__)


if __name__ == "__main__":
    main()
