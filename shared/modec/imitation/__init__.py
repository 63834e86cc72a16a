"""Learning from Meta-World's scripted experts: behaviour cloning beside SAC (``--learning sac-bc``)
and DAgger (``--learning dagger``); the losses, their schedules and settings."""
