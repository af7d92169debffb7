"""``python -m service.cli`` runs the ``ssg`` command line."""

from service.cli import main

main()
