"""Value targets and update rules (SPEC §3, §7)."""
