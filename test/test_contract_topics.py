"""The contract's topic table: well-formed, importable types and QoS, and the README shows it."""
from pathlib import Path

import pytest

from cps_msgs_py import qos, topics

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize('t', list(topics.TOPICS.values()), ids=lambda t: t.name)
def test_topic_type_and_qos_resolve(t):
    cls = t.msg_class()
    assert cls.__name__ == t.type.split('/')[-1]
    assert t.qos_profile() is qos.PROFILES[t.qos]
    assert t.name.startswith('/')
    # every placeholder is one of the robot-name placeholders
    filled = t.name_for(robot='r', parent='p', child='c')
    assert '{' not in filled


@pytest.mark.parametrize('s', list(topics.SERVICES.values()), ids=lambda s: s.name)
def test_service_type_resolves(s):
    assert s.srv_class().__name__ == s.type.split('/')[-1]


def test_latched_profiles_are_reliable_transient_local():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
    for p in (qos.MAP, qos.PLAN, qos.POSE):
        assert p.reliability == ReliabilityPolicy.RELIABLE
        assert p.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert qos.MAP.depth == 1
    for p in (qos.SCAN, qos.MEASUREMENT):
        assert p.reliability == ReliabilityPolicy.RELIABLE


def test_unknown_profile_names_itself():
    with pytest.raises(ValueError, match='NOPE'):
        qos.by_name('NOPE')


def test_readme_holds_the_current_topic_table():
    text = (ROOT / 'README.md').read_text()
    a = text.index(topics.README_BEGIN) + len(topics.README_BEGIN)
    b = text.index(topics.README_END)
    assert text[a:b].strip() == topics.markdown_table().strip(), \
        'README topic table is stale: run python -m cps_msgs_py.topics README.md'
