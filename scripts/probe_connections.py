#!/usr/bin/env python3
"""Probes a running `geogs serve` the way issue 36's hostile client did, over loopback only,
and prints one JSON object of figures (for BENCHMARKS.md "Reliability"):

- slowloris: N connections that send a partial request head (HTTP/1.1 on the REST port, the
  HTTP/2 preface cut short on the gRPC port) and then nothing; how many the server still holds
  after each second, its open file descriptors, and whether a well-behaved client gets an
  answer during the flood (GET /healthz, and CreateSession over gRPC);
- churn: K empty sessions created and closed as fast as one client can, how many the creation
  rate limit refused, and what the data directory holds afterwards.

  .venv/bin/python scripts/probe_connections.py --grpc 127.0.0.1:50051 --http 127.0.0.1:8080 \\
      --pid PID --data-dir DIR [--slowloris 800] [--hold-s 15] [--churn 300]

Every loop is bounded in count and time; only the given (loopback) addresses are contacted.
"""

import argparse
import json
import os
import socket
import sys
import time
import urllib.request
import uuid


def fds(pid):
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def still_open(conns):
    """Connections the server has not closed (a non-blocking read that would block)."""
    n = 0
    for c in conns:
        try:
            c.setblocking(False)
            data = c.recv(4096)
            if data:
                n += 1  # it answered (an error page) but left the socket open
        except BlockingIOError:
            n += 1
        except OSError:
            pass
    return n


def healthz(http, timeout=3.0):
    t = time.time()
    try:
        with urllib.request.urlopen(f"http://{http}/healthz", timeout=timeout) as r:
            return {"ok": r.status == 200, "ms": round((time.time() - t) * 1e3, 1)}
    except Exception as e:  # noqa: BLE001 - the figure is whether it worked
        return {"ok": False, "error": str(e)[:80]}


def grpc_create(grpc_addr, timeout=5.0):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "clients", "python", "src"))
    import grpc
    from geogs_client._proto.geogs.v1 import geogs_pb2 as pb
    from geogs_client._proto.geogs.v1 import geogs_pb2_grpc as rpc

    t = time.time()
    try:
        with grpc.insecure_channel(grpc_addr) as ch:
            stub = rpc.ReconstructionStub(ch)
            r = stub.CreateSession(pb.CreateSessionRequest(request_id=str(uuid.uuid4())), timeout=timeout)
            stub.CloseSession(
                pb.CloseSessionRequest(session_id=r.session_id, session_token=r.session_token), timeout=timeout
            )
        return {"ok": True, "ms": round((time.time() - t) * 1e3, 1)}
    except Exception as e:  # noqa: BLE001
        return {"ok": False, "error": str(e)[:120]}


def slowloris(addr, partial, n, hold_s, pid, http, grpc_addr):
    host, port = addr.rsplit(":", 1)
    conns, refused_at_connect = [], 0
    t0 = time.time()
    for _ in range(n):
        try:
            c = socket.create_connection((host, int(port)), timeout=2)
            c.sendall(partial)
            conns.append(c)
        except OSError:
            refused_at_connect += 1
    opened_s = time.time() - t0
    samples = []
    during = None
    for s in range(int(hold_s)):
        time.sleep(1.0)
        samples.append({"t_s": s + 1, "held": still_open(conns), "server_fds": fds(pid)})
        if s == 0:
            during = {"healthz": healthz(http), "create_session": grpc_create(grpc_addr)}
    for c in conns:
        c.close()
    return {
        "target": addr,
        "connections": n,
        "connect_errors": refused_at_connect,
        "opened_in_s": round(opened_s, 2),
        "samples": samples,
        "clients_during_flood": during,
        "after": {"healthz": healthz(http), "create_session": grpc_create(grpc_addr), "server_fds": fds(pid)},
    }


def churn(grpc_addr, k, data_dir):
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "clients", "python", "src"))
    import grpc
    from geogs_client._proto.geogs.v1 import geogs_pb2 as pb
    from geogs_client._proto.geogs.v1 import geogs_pb2_grpc as rpc

    created = limited = other = 0
    t0 = time.time()
    with grpc.insecure_channel(grpc_addr) as ch:
        stub = rpc.ReconstructionStub(ch)
        for _ in range(k):
            try:
                r = stub.CreateSession(pb.CreateSessionRequest(request_id=str(uuid.uuid4())), timeout=10)
                stub.CloseSession(
                    pb.CloseSessionRequest(session_id=r.session_id, session_token=r.session_token), timeout=30
                )
                created += 1
            except grpc.RpcError as e:
                if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    limited += 1
                else:
                    other += 1
    wall = time.time() - t0
    folders = [d for d in os.listdir(data_dir) if os.path.isdir(os.path.join(data_dir, d))]
    size = 0
    for root, _, files in os.walk(data_dir):
        size += sum(os.path.getsize(os.path.join(root, f)) for f in files)
    return {
        "attempts": k,
        "created_and_closed": created,
        "rate_limited": limited,
        "other_errors": other,
        "wall_s": round(wall, 2),
        "folders_left": len(folders),
        "bytes_left": size,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grpc", required=True)
    ap.add_argument("--http", required=True)
    ap.add_argument("--pid", type=int, required=True)
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--slowloris", type=int, default=800)
    ap.add_argument("--hold-s", type=float, default=15)
    ap.add_argument("--churn", type=int, default=300)
    a = ap.parse_args()
    for addr in (a.grpc, a.http):
        if not addr.startswith(("127.", "localhost", "[::1]")):
            sys.exit(f"{addr}: this probe only targets loopback addresses")
    out = {"server_fds_idle": fds(a.pid)}
    out["slowloris_rest"] = slowloris(
        a.http, b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ", a.slowloris, a.hold_s, a.pid, a.http, a.grpc
    )
    time.sleep(2)
    out["slowloris_grpc"] = slowloris(
        a.grpc, b"PRI * HTTP/2.0\r\n\r\nS", a.slowloris, a.hold_s, a.pid, a.http, a.grpc
    )
    time.sleep(2)
    out["churn"] = churn(a.grpc, a.churn, a.data_dir)
    out["server_fds_end"] = fds(a.pid)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
