"""The unknown-aircraft benchmark's sizes (apart from its code, which imports torch: the CLI parser reads these)."""

# The bench's family: the three named cases and two seeded draws (+-25 % per term, +-10 % mass).
FAMILY = ("more-drag", "less-lift", "weak-pitch", "seed:1", "seed:2")
MINUTES_PER_SPAN = 1.5  # the shipped model's campaign: 5
ITERATIONS = 1200  # the shipped model's: 3000
POLISH = 80  # the shipped model's: 200
