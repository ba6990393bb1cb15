"""``python -m rwdr.bench``."""

from rwdr.bench import main

main()
