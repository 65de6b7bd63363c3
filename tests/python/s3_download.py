"""Copies every object under s3://BUCKET/PREFIX/ into the folder DEST (as `aws s3 sync` would),
with boto3: how a warehouse filled by sharded workers on an object store reaches the machine
that runs the whole-warehouse stages. Endpoint and credentials from the AWS_* environment.

Usage: s3_download.py BUCKET PREFIX DEST
Prints {"objects": N, "bytes": B}.
"""
import json
import os
import sys

import boto3

bucket, prefix, dest = sys.argv[1], sys.argv[2].strip("/") + "/", sys.argv[3]
s3 = boto3.client("s3", endpoint_url=os.environ.get("AWS_ENDPOINT_URL"))
objects = total = 0
for page in s3.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
    for o in page.get("Contents", []):
        path = os.path.join(dest, o["Key"][len(prefix):])
        os.makedirs(os.path.dirname(path), exist_ok=True)
        s3.download_file(bucket, o["Key"], path)
        objects += 1
        total += o["Size"]
print(json.dumps({"objects": objects, "bytes": total}))
