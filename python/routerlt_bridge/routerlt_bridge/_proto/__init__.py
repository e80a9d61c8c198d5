"""Generated from proto/routerlt/v1/bridge.proto by `python -m routerlt_bridge.regen`; do not edit."""
