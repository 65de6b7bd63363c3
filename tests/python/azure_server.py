"""A local Azure blob store for the object-store tests: Azurite (npm, tests/node) on 127.0.0.1.

Usage: azure_server.py PORT CONTAINER
Starts Azurite's blob service with its data in a temporary folder, creates CONTAINER in the
emulator's well-known account, prints {"endpoint": URL} on one line, then serves until its
stdin closes (the test holding the pipe ends or is killed).
"""
import json
import pathlib
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time

from azure.storage.blob import BlobServiceClient

port, container = int(sys.argv[1]), sys.argv[2]
here = pathlib.Path(__file__).resolve().parent
binary = here.parent / "node" / "node_modules" / ".bin" / "azurite-blob"
if not binary.exists():
    found = shutil.which("azurite-blob")
    if found is None:
        sys.exit(f"azurite-blob not found: run `npm ci --prefix {here.parent / 'node'}`")
    binary = pathlib.Path(found)
data = tempfile.mkdtemp(prefix="sogm-azurite-")
# Azurite's own output goes to a file that is shown if it stops while a test still uses it: the
# tests then see only connections refused, retried for minutes.
log = open(pathlib.Path(data) / "azurite.log", "w+b")
server = subprocess.Popen(
    [str(binary), "--blobHost", "127.0.0.1", "--blobPort", str(port), "--location", data,
     "--silent", "--skipApiVersionCheck", "--disableTelemetry"],
    stdout=log,
    stderr=log,
)
deadline = time.time() + 60
while True:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        break
    except OSError:
        if time.time() > deadline or server.poll() is not None:
            server.kill()
            sys.exit("azurite-blob did not start")
        time.sleep(0.2)
endpoint = f"http://127.0.0.1:{port}"
# The emulator's fixed development account (documented by Azurite).
account = "devstoreaccount1"
key = "Eby8vdM02xNOcqFlqUwJPLlmEtlCDXJ1OUzFT50uSRZ6IFsuFq2UVErCz4I6tq/K1SZFPTOtr/KBHBeksoGMGw=="
service = BlobServiceClient.from_connection_string(
    f"DefaultEndpointsProtocol=http;AccountName={account};AccountKey={key};"
    f"BlobEndpoint={endpoint}/{account};"
)
service.create_container(container)
print(json.dumps({"endpoint": endpoint}), flush=True)
done = threading.Event()


def watch():
    code = server.wait()
    if not done.is_set():
        log.flush()
        log.seek(0)
        tail = log.read()[-4000:].decode("utf-8", "replace")
        print(f"azure_server.py: azurite-blob exited with code {code} while in use; its output:\n{tail}",
              file=sys.stderr, flush=True)


threading.Thread(target=watch, daemon=True).start()
sys.stdin.read()
done.set()
server.terminate()
server.wait()
shutil.rmtree(data, ignore_errors=True)
