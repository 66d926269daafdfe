"""Recording tools: record, replay, inspect and export MCAP logs of coplanar sessions."""
