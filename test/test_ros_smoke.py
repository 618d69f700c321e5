"""The ROS test harness itself: an isolated domain, a Context per test, processes reaped."""



def test_context_and_node(ros):
    assert ros.node.get_name() == "test_client"
    assert 1 <= int(ros.env["ROS_DOMAIN_ID"]) <= 100
    assert ros.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
