"""Run the quickstart against a real S3 API: moto's server on 127.0.0.1, started and stopped here.

    .venv/bin/python scripts/quickstart-s3.py [ravla compose options …]

Needs the s3 extra (pip install 'ravla[s3]': s3fs and moto[server]). Nothing leaves this machine:
the endpoint is the local moto server, the credentials are dummies, EC2 metadata lookups are off,
and stage outputs are staged in a temporary directory. Prints what ran and what the bucket holds.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

BUCKET, PREFIX = "ravla-quickstart", "runs"


def main(extra: list[str]) -> int:
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one log line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    staging = tempfile.mkdtemp(prefix="ravla-s3-staging-")
    env = {
        **os.environ,
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_DEFAULT_REGION": "us-east-1",
        "AWS_EC2_METADATA_DISABLED": "true",
        "XDG_CACHE_HOME": staging,
    }
    env.pop("AWS_PROFILE", None)
    os.environ.update({k: env[k] for k in env if k.startswith("AWS_")})
    try:
        import boto3

        boto3.client("s3").create_bucket(Bucket=BUCKET)
        root = f"s3://{BUCKET}/{PREFIX}"
        ravla = [str(Path(sys.executable).with_name("ravla"))]
        steps = [
            ravla + ["compose", "configs/quickstart.yaml", "-o", f"store.root={root}", *extra],
            ravla + ["buffer", "verify", f"{root}/quickstart"],
            ravla + ["buffer", "info", f"{root}/quickstart"],
        ]
        print(f"moto S3 server on http://{host}:{port}, bucket {BUCKET}", flush=True)
        for cmd in steps:
            print(f"\n$ ravla {' '.join(cmd[1:])}", flush=True)
            t0 = time.perf_counter()
            rc = subprocess.run(cmd, env=env).returncode
            print(f"(exit {rc}, {time.perf_counter() - t0:.0f} s)", flush=True)
            if rc:
                return rc
        import s3fs

        fs = s3fs.S3FileSystem()
        found = fs.find(f"{BUCKET}/{PREFIX}/quickstart", detail=True)
        per: Counter[str] = Counter()
        size: Counter[str] = Counter()
        for name, info in found.items():
            top = name.split("/")[3]
            per[top] += 1
            size[top] += int(info["size"])
        print(f"\nobjects under {root}/quickstart:")
        for top in sorted(per):
            print(f"  {top:<16} {per[top]:>6} objects {size[top] / 2**20:8.2f} MiB")
        return 0
    finally:
        server.stop()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
