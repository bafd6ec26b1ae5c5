"""The cockpit's parts; the node itself is nac_ros/nodes/cockpit_node.py.

- ``driver.py``: held input → the command sent (the set-point rule)
- ``page_data.py``: what the page is sent, from untrusted messages; a new recording's name
- ``hosts.py``: which requests are served (Host and Origin checks)
- ``ros_thread.py``: work handed from the web thread to the executor's thread
- ``files.py``: the page's files, the bag list and its reports
- ``coach.py``: coaching, who drives: the policy's advice or the person's held keys
- ``loop_thread.py``: the asyncio loop's thread beside rclpy's
- ``web.py``: the aiohttp server, its state and the websocket loop
"""
