"""``python -m study``: the ``slotmim-study`` command."""

from study.cli import main

if __name__ == "__main__":
    main()
