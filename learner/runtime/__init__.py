"""Process plumbing that the learner, the evaluators and the services share, and nothing of RL: JAX processes
as Ray actors (`actors`), starting or joining Ray with the compilation cache its processes share (`cluster`),
compiled programs kept on disk (`programs`), bytes moved between host, device and processes, counted
(`transfers`), and fault injection for tests (`faults`). Here, under `learner/`, because the evaluators and the
learner use it and neither may import `services`. Importing the package imports nothing."""
