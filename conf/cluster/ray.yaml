# Join a running Ray cluster; run_dir must then be a URL every worker reaches (s3://, gs://, shared FS).
mode: ray
address: auto
