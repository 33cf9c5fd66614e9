"""Looking at runs: the replay page, the live view (`gbpswarm watch`) and the MCAP export."""
