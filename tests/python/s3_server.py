"""A local S3-compatible server for the object-store tests: moto in server mode on 127.0.0.1.

Usage: s3_server.py PORT BUCKET
Starts the server, creates BUCKET, prints {"endpoint": URL} on one line, then serves until its
stdin closes (the test holding the pipe ends or is killed).
"""
import json
import logging
import sys

import boto3
from moto.server import ThreadedMotoServer

port, bucket = int(sys.argv[1]), sys.argv[2]
# One log line per request would bury the test's own output.
logging.getLogger("werkzeug").setLevel(logging.ERROR)
server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
server.start()
endpoint = f"http://127.0.0.1:{port}"
s3 = boto3.client(
    "s3",
    endpoint_url=endpoint,
    aws_access_key_id="test",
    aws_secret_access_key="test",
    region_name="us-east-1",
)
s3.create_bucket(Bucket=bucket)
print(json.dumps({"endpoint": endpoint}), flush=True)
sys.stdin.read()
server.stop()
