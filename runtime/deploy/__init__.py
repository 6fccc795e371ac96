"""Deploy-to-rig: signed controller artifacts sent over Zenoh (mutual TLS + access control) to a running
HIL loop, swapped in at a tick boundary, with rollback, shadow mode, status, telemetry and an audit log.

Rig side: ``service.start_deploy_service``; deploying side: ``client.DeployClient`` and
``runtime.cli_deploy`` (``quakeloop deploy | rollback | status``, ``deploy-to-rig``).
"""
