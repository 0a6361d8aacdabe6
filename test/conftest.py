"""A failing test (or fixture) that runs nodes gets the tail of each node's log in its report:
a rare failure on CI then says what the nodes were doing."""
import pytest

LOG_TAIL_CHARS = 2500


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if not rep.failed:
        return
    import ros_util

    for nodes in list(ros_util.LIVE):
        for p in nodes.procs:
            rep.sections.append((f'node log {p.spec.name} ({p.log_path})',
                                 p.log_text()[-LOG_TAIL_CHARS:]))
