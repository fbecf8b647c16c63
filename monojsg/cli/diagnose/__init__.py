"""``monojsg diagnose …``: the diagnostic commands (argument parsing; the instruments are in monojsg.diagnostics)."""
