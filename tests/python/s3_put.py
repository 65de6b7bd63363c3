"""Writes TEXT as the object s3://BUCKET/KEY with boto3 (endpoint and credentials from the AWS_*
environment), as another machine's sogm would: how a test leaves a stage lease behind by a
worker that died.

Usage: s3_put.py BUCKET KEY TEXT
Prints {"key": KEY}.
"""
import json
import os
import sys

import boto3

bucket, key, text = sys.argv[1], sys.argv[2], sys.argv[3]
boto3.client("s3", endpoint_url=os.environ.get("AWS_ENDPOINT_URL")).put_object(Bucket=bucket, Key=key, Body=text.encode())
print(json.dumps({"key": key}))
