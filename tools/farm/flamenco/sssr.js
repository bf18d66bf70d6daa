// Flamenco job type "SSSR": render a .blend's SSSR passes and run SSSR on them, in chunks of
// frames, with Blender's own farm manager (https://flamenco.blender.org). Install: copy this file
// into the Manager's `scripts/` folder and restart the Manager (docs/farm.md). Each task runs
// `blender -c sssr render` (the SSSR extension's command, installed on every Worker) on one chunk;
// a chunk after the scene's first frame pre-rolls the temporal history (--preroll), so the chunks'
// frames equal a single run's. All chunks write into one output folder.

const JOB_TYPE = {
    label: "SSSR",
    description: "FidelityFX-style screen-space reflections for Cycles renders, in chunks of frames",
    settings: [
        // Evaluated in Blender by the Flamenco add-on when the job is submitted.
        { key: "frames", type: "string", required: true,
          eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
          evalInfo: { showLinkButton: true, description: "Scene frame range" },
          description: "Frames to do, e.g. 1-240 or 1,5,9-12" },
        { key: "chunk_size", type: "int32", default: 12, propargs: { min: 1, max: 1000 },
          description: "Frames per task (each task loads the scene once and pre-rolls the history)" },
        { key: "output_dir", type: "string", subtype: "dir_path", required: true,
          eval: "str(Path(abspath(C.scene.render.filepath or '//')).parent / 'sssr')",
          description: "The shared output folder (passes/, frame_NNNN.sssr.exr/.json)" },
        { key: "preset", type: "string", default: "balanced",
          choices: ["fast", "balanced", "high", "reference"], description: "SSSR preset" },
        { key: "preroll", type: "int32", default: -1, propargs: { min: -1, max: 10000 },
          description: "Frames a chunk runs before its first one (-1: what the temporal history needs)" },
        // Set by the Flamenco add-on (the file it packed or shares with the Workers).
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "Path of the .blend on the Workers" },
    ],
};

function compileJob(job) {
    const settings = job.settings;
    if (!settings.frames || !settings.blendfile || !settings.output_dir) {
        throw "SSSR job: frames, blendfile and output_dir are required";
    }
    const chunks = frameChunker(settings.frames, settings.chunk_size);
    for (const chunk of chunks) {
        const task = author.Task(`sssr-${chunk}`, "blender");
        task.addCommand(author.Command("exec", {
            exe: "{blender}",
            args: ["-c", "sssr", "render", settings.blendfile,
                   "--frames", chunk,
                   "--out", settings.output_dir,
                   "--preset", settings.preset,
                   "--preroll", String(settings.preroll)],
        }));
        job.addTask(task);
    }
}
