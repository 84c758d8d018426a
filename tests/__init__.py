"""The test suite, laid out like the code it tests.

    tests/<package>/test_<module>.py   the unit and branch cases of one module (packages: builders, slotmim,
                                       evals, core = slotmim_core, viewer; sub-packages get sub-folders:
                                       builders/sources/, builders/sources/ego4d/, evals/manipulation/,
                                       core/robots/); test_<module>_<topic>.py where one module has a large
                                       topic of its own (test_images_fuzz.py, test_runner_resume.py)
    tests/test_*.py                    the layout test and the end-to-end tests that cross packages (demo
                                       build, study, torchrun training, the browser, packaging, CLI conventions)
    tests/helpers/                     what test modules import (never conftest): run_cli, BIN, REPO,
                                       one_line_error, and the data generators
    conftest.py (per folder)           shared fixtures: tests/conftest.py for the whole suite (sample tree,
                                       demo build, catalogs), a folder's own for that folder

Every folder is a package (so two folders may each hold a test_cli.py); modules import as `tests.<...>`.
"""
