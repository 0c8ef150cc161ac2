"""Small studies shared by the GUI tests."""

# 1 practice (2 s), one 3 s trial per condition, a 2 s break between the conditions
TINY_STUDY = """
id = "tiny"
seed = 1
conditions = [{ name = "adaptive", mode = "adaptive" }, { name = "fixed", mode = "fixed" }]
[[blocks]]
name = "paper"
scenario = "paper"
duration_s = 3.0
laps = 1
[practice]
trials = 1
duration_s = 2.0
[breaks]
duration_s = 2.0
[live]
countdown_s = 0
[simulated]
change = { kind = "fixed", min_s = 1.0 }
"""
