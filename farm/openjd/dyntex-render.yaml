# Open Job Description template: render a dyntex-cl loop in chunks of frames.
#
#   openjd run farm/openjd/dyntex-render.yaml \
#     -p SceneFile=$PWD/scene.toml -p OutputPattern=$PWD/out/frame.####.exr -p Frames=0-239 -p ChunkSize=24
#
# The Prepare step builds the prepared rig once (scene parsed, layers read, meshes built, keyed by
# content) into CacheDir, shared storage the render nodes see; every Render task then starts from it
# instead of preparing again, handing its chunk to the session's warm 'dyntex serve' (a step
# environment) when it answers. Each task renders one contiguous chunk of frames with
# --skip-existing, so a requeued or interrupted task resumes where it stopped; frames appear only when
# complete. An empty CacheDir means each node's DYNTEX_CACHE, else its user cache folder.
#
# This is the farm's job template: the commands it runs are those of dyntex_cl/farm/ (dyntex serve,
# the client behind dyntex render --server) and dyntex prepare (docs/DESIGN.md, "The house").
specificationVersion: jobtemplate-2023-09
extensions:
  - TASK_CHUNKING
name: "dyntex-cl render"
parameterDefinitions:
  - name: SceneFile
    type: PATH
    objectType: FILE
    dataFlow: IN
    description: The scene.toml to render.
  - name: OutputPattern
    type: PATH
    dataFlow: OUT
    description: Output pattern with the frame number as '####' (e.g. /shots/s01/frame.####.exr).
  - name: Frames
    type: STRING
    default: "0-239"
    description: Frames to render, e.g. 0-239 (one loop of 8 s at 30 fps).
  - name: ChunkSize
    type: INT
    default: 24
    minValue: 1
    description: Frames per task.
  - name: CacheDir
    type: STRING
    default: ""
    description: Prepared-rig store shared by the nodes (empty = DYNTEX_CACHE, else the user cache folder).
  - name: DyntexCommand
    type: STRING
    default: dyntex
    description: The dyntex executable (a full path if it is not on PATH; the real script, not a pyenv shim, which costs every task a shell and pyenv).
steps:
  - name: Prepare
    script:
      actions:
        onRun:
          command: "{{Param.DyntexCommand}}"
          args:
            - prepare
            - "{{Param.SceneFile}}"
            - --cache
            - "{{Param.CacheDir}}"
  - name: Render
    dependencies:
      - dependsOn: Prepare
    stepEnvironments:
      # One warm dyntex process per session renders the session's chunks: a task then pays for a
      # small client, not for a Python with NumPy, OpenCL and the kernels. A task that
      # finds no server (it failed to start, or died) renders in its own process, the same files.
      - name: DyntexServer
        script:
          actions:
            onEnter:
              command: "{{Param.DyntexCommand}}"
              args: [serve, --socket, "{{Session.WorkingDirectory}}/dyntex.sock", --detach]
            onExit:
              command: "{{Param.DyntexCommand}}"
              args: [serve, --socket, "{{Session.WorkingDirectory}}/dyntex.sock", --stop]
    parameterSpace:
      taskParameterDefinitions:
        - name: Frame
          type: CHUNK[INT]
          range: "{{Param.Frames}}"
          chunks:
            defaultTaskCount: "{{Param.ChunkSize}}"
            rangeConstraint: CONTIGUOUS
    script:
      actions:
        onRun:
          command: "{{Param.DyntexCommand}}"
          args:
            - render
            - "{{Param.SceneFile}}"
            - -o
            - "{{Param.OutputPattern}}"
            - --frames
            - "{{Task.Param.Frame}}"
            - --skip-existing
            - --cache
            - "{{Param.CacheDir}}"
            - --server
            - "{{Session.WorkingDirectory}}/dyntex.sock"
          cancelation:
            mode: NOTIFY_THEN_TERMINATE
            notifyPeriodInSeconds: 30
