"""The bus of a deployment: the embedded Zenoh router (``router``), the access-control policy
it enforces, generated from the roles and the communication graph (``acl``), and the network
namespaces that put each process on its own host (``netns``). Above ``deploy.scenario`` only."""
