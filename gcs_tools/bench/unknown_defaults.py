"""The unknown-aircraft benchmark's sizes (apart from its code, which imports torch: the CLI parser reads these)."""

# The bench's family: the three named cases and two seeded draws (+-25 % per term, +-10 % mass).
FAMILY = ("more-drag", "less-lift", "weak-pitch", "seed:1", "seed:2")
MINUTES_PER_SPAN = 1.5  # the shipped model's campaign: 5
ITERATIONS = 1200  # the shipped model's: 3000
# L-BFGS polish steps: the q' row needs them. On 1.5 min/span campaigns (docs/learning.md, "The polish"),
# held-out q' against the true-g floor: weak-pitch 4.1x at 80, 2.2x at 200, 1.2x at 400, 1.1x at 800;
# seed:2 11.1x at 80, 3.8x at 400, 2.2x at 800, 1.8x at 1600 (about 4 min of training per variant here).
POLISH = 1600  # the shipped model's: 200
