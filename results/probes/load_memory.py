"""What does --load cost in memory, for a real agent and for the worst files made to cost more?
Each file is loaded in a fresh process (python -c, udrl imported first), which prints its peak
resident memory above what was resident once udrl was imported and an environment made
(resource.getrusage against /proc/self/statm: Linux), and how the load ended.

The files: none at all (the measure's own floor); the largest committed agent
(results/agents/CartPole-v1-rf-seed44); and, crafted from it, a member that inflates to 1 GiB while
its header says 300 bytes, a directory that claims 65,535 members, 2,500,000 one-step episodes,
an agent.json of 24 MB of commands (within the 32 MB that --load reads), honest float32 states of
24 MB in a buffer that claims them, and 12 MB of states with a table 100 times as long.

Usage, from the checkout: python results/probes/load_memory.py
"""

import io
import json
import subprocess
import sys
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parents[2]
REAL = HERE / "results" / "agents" / "CartPole-v1-rf-seed44" / "agent.zip"
MEASURE = """
import os, resource, sys, udrl
udrl.make_env("CartPole-v1").close()
with open("/proc/self/statm") as f:  # the memory resident now, in kB
    before = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1024
try:
    udrl.load_agent(sys.argv[1], quiet=True)
    said = "loaded"
except udrl.UdrlError as e:
    said = "refused: " + str(e).split(": ", 2)[-1][:90]
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print((peak - before) / 1024, said)
"""


def members(data: bytes) -> dict:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {name: z.read(name) for name in z.namelist()}


def zipped(files: dict) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            z.writestr(name, data)
    return out.getvalue()


def npy(array) -> bytes:
    out = io.BytesIO()
    np.save(out, array)
    return out.getvalue()


def bomb(files: dict) -> bytes:
    packed = zlib.compressobj(9, zlib.DEFLATED, -15)
    body = b"".join(packed.compress(bytes(1 << 20)) for _ in range(1 << 10)) + packed.flush()
    info = zipfile.ZipInfo("buffer/states.npy")
    info.compress_type, info.file_size, info.compress_size, info.CRC = zipfile.ZIP_DEFLATED, 300, len(body), 0
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            if name != "buffer/states.npy":
                z.writestr(name, data)
        info.header_offset = z.start_dir
        z.fp.write(info.FileHeader(False) + body)
        z.start_dir = z.fp.tell()
        z.filelist.append(info)
        z.NameToInfo[info.filename] = info
    return out.getvalue()


def many_members(files: dict) -> bytes:
    data = bytearray(zipped(files))
    data[-12:-10] = (0xFFFF).to_bytes(2, "little")  # the end record's count; zipfile would read them all
    return bytes(data)


def big_json(files: dict) -> bytes:
    meta = json.loads(files["agent.json"])
    meta["commands"] = [[123.456789, 321.123456]] * (24 * 2**20 // 26)
    return zipped({**files, "agent.json": json.dumps(meta).encode()})


def big_buffer(files: dict, table_times: int = 1, mb: int = 24) -> bytes:
    meta = json.loads(files["agent.json"])
    meta["settings"].update(buffer_size=100_000)
    n = mb * 2**20 // 16 // 500  # episodes of 500 steps, 4 float32 each
    changed = {
        "agent.json": json.dumps(meta).encode(),
        "buffer/lengths.npy": npy(np.full(n, 500, dtype=np.int64)),
        "buffer/states.npy": npy(np.random.default_rng(0).random((n * 500, 4), dtype=np.float32)),
        "buffer/actions.npy": npy(np.zeros(n * 500, dtype=np.uint8)),
        "buffer/rewards.npy": npy(np.ones(n * 500, dtype=np.float32)),
    }
    if table_times > 1:
        X = np.load(io.BytesIO(files["table/X.npy"]))
        y = np.load(io.BytesIO(files["table/y.npy"]))
        changed.update({"table/X.npy": npy(np.tile(X, (table_times, 1))), "table/y.npy": npy(np.tile(y, table_times))})
    return zipped({**files, **changed})


def one_step_episodes(files: dict, n: int = 2_500_000) -> bytes:
    meta = json.loads(files["agent.json"])
    meta["settings"].update(buffer_size=n)
    buffer = {"lengths": np.ones(n, np.uint8), "states": np.zeros((n, 4), np.float16), "actions": np.zeros(n, np.uint8)}
    buffer["rewards"] = np.zeros(n, np.float16)
    changed = {f"buffer/{k}.npy": npy(v) for k, v in buffer.items()}
    return zipped({**files, "agent.json": json.dumps(meta).encode(), **changed})


def main() -> None:
    files = members(REAL.read_bytes())
    cases = {
        "no file (what loading nothing costs)": None,
        "the largest committed agent": REAL.read_bytes(),
        "a member inflating to 1 GiB": bomb(files),
        "a directory claiming 65,535 members": many_members(files),
        "an agent.json of 24 MB": big_json(files),
        "2,500,000 one-step episodes": one_step_episodes(files),
        "24 MB of states": big_buffer(files),
        "12 MB of states, a table 100 times as long": big_buffer(files, 100, 12),
    }
    folder = Path(tempfile.mkdtemp())
    for name, data in cases.items():
        (folder / "agent.zip").unlink(missing_ok=True)
        if data is not None:
            (folder / "agent.zip").write_bytes(data)
        done = subprocess.run(
            [sys.executable, "-c", MEASURE, str(folder / "agent.zip")], capture_output=True, encoding="utf-8", cwd=HERE
        )
        mb, _, said = done.stdout.strip().partition(" ")
        size = len(data or b"") / 1e6
        print(f"{name:44s} {size:6.2f} MB file: peak {float(mb or 'nan'):6.1f} MB above what was resident; {said}")
        if done.returncode:
            print(done.stderr[-500:])


if __name__ == "__main__":
    main()
