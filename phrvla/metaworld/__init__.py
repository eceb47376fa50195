"""Meta-World: scripted-expert demonstrations (`record`) and closed-loop evaluation (`evaluate`).

Both use `env.MetaworldSim`, lerobot's own Meta-World environment at a chosen render size.
"""
