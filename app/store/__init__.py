"""Everything SQL: tables, engine and migrations, the labeling queue, runs, leases, accounts, JSONL, metrics."""
