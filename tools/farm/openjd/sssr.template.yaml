# Open Job Description job template (the job format of AWS Deadline Cloud; https://github.com/OpenJobDescription):
# render a .blend's SSSR passes and run SSSR on them, in chunks of frames. Each chunk is one task
# running `blender -c sssr render` (the installed extension's command) on its frames; a chunk that
# starts after the scene's first frame pre-rolls the temporal history (--preroll), so the chunks'
# frames equal a single run's (docs/farm.md). Chunks write into one output folder.
#
#   openjd check tools/farm/openjd/sssr.template.yaml
#   openjd run tools/farm/openjd/sssr.template.yaml -p SceneFile=/shots/a.blend -p Frames=1-240 \
#       -p ChunkSize=12 -p OutputDir=/shots/a/sssr
specificationVersion: 'jobtemplate-2023-09'
extensions:
- TASK_CHUNKING
name: "SSSR {{RawParam.SceneFile}} frames {{Param.Frames}}"
parameterDefinitions:
- name: SceneFile
  type: PATH
  objectType: FILE
  dataFlow: IN
  description: The .blend to render.
- name: Frames
  type: STRING
  default: "1-12"
  description: "Frames to do, as OpenJD integer ranges: 1-240, 1-240:2, 1,5,9-12."
- name: ChunkSize
  type: INT
  default: 12
  minValue: 1
  description: Frames per task (each task loads the scene once and pre-rolls the history).
- name: OutputDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: OUT
  description: The shared output folder (passes/, frame_NNNN.sssr.exr/.json, batch-report.json).
- name: Preset
  type: STRING
  default: balanced
  allowedValues: [fast, balanced, high, reference]
- name: Resolution
  type: STRING
  default: "100%"
  description: "Render size: a percentage of the scene's (50%) or WxH (640x360)."
- name: Samples
  type: INT
  default: 0
  minValue: 0
  description: Cycles samples per pixel for the passes (0 = the scene's).
- name: Preroll
  type: INT
  default: -1
  minValue: -1
  description: "Frames a chunk runs before its first one (-1 = what the temporal history needs)."
- name: BlenderExecutable
  type: STRING
  default: blender
  description: The Blender 5.0 executable on the workers, with the SSSR extension installed.
steps:
- name: SSSR
  parameterSpace:
    taskParameterDefinitions:
    - name: Frames
      type: CHUNK[INT]
      range: "{{Param.Frames}}"
      chunks:
        defaultTaskCount: "{{Param.ChunkSize}}"
        rangeConstraint: CONTIGUOUS
  script:
    actions:
      onRun:
        command: "{{Param.BlenderExecutable}}"
        args:
        - "-c"
        - sssr
        - render
        - "{{Param.SceneFile}}"
        - "--frames"
        - "{{Task.Param.Frames}}"
        - "--out"
        - "{{Param.OutputDir}}"
        - "--preset"
        - "{{Param.Preset}}"
        - "--resolution"
        - "{{Param.Resolution}}"
        - "--samples"
        - "{{Param.Samples}}"
        - "--preroll"
        - "{{Param.Preroll}}"
