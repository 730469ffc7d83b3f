# hadolint settings for docker/Dockerfile*, used by `cargo test -p mcrl --test e2e containers`.
ignored:
  # Debian/Ubuntu package versions change with every point release; the base images are pinned.
  - DL3008
failure-threshold: info
