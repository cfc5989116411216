"""`bev_managed_node`: bev_node as a managed (lifecycle) node, for bring-ups that sequence
their nodes (Nav2's lifecycle manager, `ros2 lifecycle set`).

    unconfigured --configure--> inactive: the checkpoint loaded, its model processes running,
                                          the publishers made (silent while inactive)
    inactive --activate--> active: subscribed, inferring, publishing (the grid, the heatmap,
                                   ~/debug/*, /diagnostics)
    active --deactivate--> inactive: unsubscribed and silent; the model stays loaded
    inactive --cleanup--> unconfigured: the model processes and publishers gone
    any --shutdown--> finalized: everything freed, and the process exits 0 (as Nav2's
                                 lifecycle nodes end under their manager)

A transition the current state does not have (activate while unconfigured, a bad id or
label) is answered success=false with a warning and changes nothing, as rclcpp_lifecycle
answers it; rclpy itself would raise out of the executor and end the process.
A configure that cannot load (a bad parameter, checkpoint or device) fails with the reason
in the log and leaves the node unconfigured, to be configured again once the parameters are
fixed (`ros2 param set` takes every parameter while unconfigured).
"""

from __future__ import annotations

import sys

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from oebevseg_ros.bev_node import BevParts
from oebevseg_ros.node_process import run, startup_error

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class ManagedBevNode(BevParts, LifecycleNode):
    def __init__(self, **kwargs) -> None:
        super().__init__("bev_node", **kwargs)
        self.declare(fixed=False)
        self._pubs: list = []
        self.finished = False  # finalized: main() ends the process
        self._refuse_unavailable_transitions()

    def _refuse_unavailable_transitions(self) -> None:
        """Answer a ChangeState request whose transition id the current state lacks with
        success=false (rclpy's service calls the state machine, which raises RCLError out of
        the spin loop; a request by label is already checked by rclpy)."""
        service = self._service_change_state
        answer = service.callback

        def change_state(request, response):
            t = request.transition
            if not t.label and t.id not in {d[0] for d in
                                            self._state_machine.available_transitions}:
                self.get_logger().warning(
                    f"transition {t.id} is not available from state "
                    f"{self._state_machine.current_state[1]}: refused, nothing changed")
                response.success = False
                return response
            return answer(request, response)

        service.callback = change_state

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.load()
        except Exception as e:  # noqa: BLE001 - sorted by startup_error
            if not startup_error(e):
                raise
            self.get_logger().error(f"configure failed: {e}")
            return FAILURE
        self._pubs = self.make_publishers(self.create_lifecycle_publisher)
        self.get_logger().info(f"configured: {self.describe_start()}")
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.start()
        return super().on_activate(state)  # the lifecycle publishers publish from now on

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.stop()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._free()
        return SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._free()
        self.get_logger().info("finalized: exiting")
        self.finished = True
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._free()
        return SUCCESS  # back to unconfigured

    def _free(self) -> None:
        self.unload()
        for pub in self._pubs:
            self.destroy_lifecycle_publisher(pub)
        self._pubs = []

    def shutdown(self) -> None:
        """The process ends (SIGINT / SIGTERM) in whatever state: free everything."""
        self._free()


def main(argv: list[str] | None = None) -> int:
    """Entry point of `ros2 run oebevseg_ros bev_managed_node`."""
    return run(ManagedBevNode, argv)


if __name__ == "__main__":
    sys.exit(main())
