//! Named initial poses, as joint angles of one leg in its own frame (the same for all six legs:
//! every leg frame points outward from its hip).

use shared::{InitialPose, NUM_JOINTS};

/// Coxa, femur, tibia angles (rad) of every leg in `pose`.
pub fn leg_angles(pose: InitialPose) -> [f32; 3] {
    match pose {
        // Femur slightly up, tibia swung outward: the feet rest on the ground far from the
        // hips and the torso lies on the ground, as at the start of the paper's stand-up task.
        InitialPose::Lying => [0.0, 0.3, 1.0],
        // Femur slightly up, tibia nearly vertical with the foot a little outward of the knee.
        InitialPose::Standing => [0.0, 0.3, -0.2],
    }
}

/// All 18 joint angles of `pose`.
pub fn joint_angles(pose: InitialPose) -> [f32; NUM_JOINTS] {
    let leg = leg_angles(pose);
    std::array::from_fn(|i| leg[i % 3])
}
