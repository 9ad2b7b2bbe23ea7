"""Small tasks built to test what the scripts claim (importable as `--env tasks.<module>:<EnvId>`:
a script's folder, algos/, is on sys.path when it runs)."""
