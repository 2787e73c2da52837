"""The games: ale-py's Atari vector env and its protocols (ale.py), the built-in Catch (toy.py),
game names (games.py) and their published scores (scores.py)."""
