"""Where data enters: MCAP logs (streaming frame assembly) and the R3 light release."""
