//! Forward kinematics of robots/hsr and robots/pr2 against reference values. The numbers below
//! were computed once from the public reference descriptions (HSR-B `hsrb_vbase.urdf`, PR2
//! `pr2_vbase.urdf`, with the PR2's left arm at the tucked angles our URDF fixes it at) for the
//! nominal pose and seven spread-out configurations; our own URDFs must reproduce them.

use std::path::Path;

use inteliplan::motion::kin::Chain;
use inteliplan::motion::robot::Robot;
use nalgebra::{Quaternion, UnitQuaternion};

struct Case {
    q: &'static [(&'static str, f64)],
    position: [f64; 3],
    quaternion_wxyz: [f64; 4],
}

const HSR_PALM: &[Case] = &[
    Case {
        q: &[
            ("base_x_joint", 0.0),
            ("base_y_joint", 0.0),
            ("base_yaw_joint", 0.0),
            ("head_pan_joint", 0.0),
            ("head_tilt_joint", 0.0),
            ("arm_lift_joint", 0.0),
            ("arm_flex_joint", 0.0),
            ("arm_roll_joint", -1.57),
            ("wrist_flex_joint", -1.57),
            ("wrist_roll_joint", 0.0),
        ],
        position: [0.14611189147703316, -0.06250946682135859, 0.673111887707676],
        quaternion_wxyz: [
            0.4999998414658656,
            0.4999998414658657,
            -0.49960183664468505,
            0.5003981633554184,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -1.3637854011999906),
            ("base_y_joint", 0.6625258303999999),
            ("base_yaw_joint", -1.3111629379999954),
            ("head_pan_joint", 0.5454515252500087),
            ("head_tilt_joint", -1.1825873980829928),
            ("arm_lift_joint", 0.4774404555480032),
            ("arm_flex_joint", -1.6029590057999883),
            ("arm_roll_joint", 0.8203932200000281),
            ("wrist_flex_joint", -1.255337005493974),
            ("wrist_roll_joint", 0.8955553695360368),
        ],
        position: [-1.0528340185859042, 0.20777184770657658, 0.7144009332262612],
        quaternion_wxyz: [
            -0.3576210576448828,
            0.3475133139483851,
            -0.8415442672751384,
            0.2077135575111002,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -0.7275708023999812),
            ("base_y_joint", 1.2987404292000235),
            ("base_yaw_joint", -0.6749483392000002),
            ("head_pan_joint", 1.1419027116250042),
            ("head_tilt_joint", -0.8501652702099953),
            ("arm_lift_joint", 0.5871874738410023),
            ("arm_flex_joint", -1.2848517063999907),
            ("arm_roll_joint", 1.4566078188000233),
            ("wrist_flex_joint", -0.755908545435978),
            ("wrist_roll_joint", 1.5190456763599762),
        ],
        position: [-0.17219960446700633, 1.0791215917479908, 1.0492569513355836],
        quaternion_wxyz: [
            -0.7459857883944413,
            0.13540240791243127,
            -0.6453963813325003,
            0.09292417558393203,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -0.09135620359998597),
            ("base_y_joint", 1.9349550279999903),
            ("base_yaw_joint", -0.03873374040000499),
            ("head_pan_joint", 1.7383538979999997),
            ("head_tilt_joint", -0.5177431423369978),
            ("arm_lift_joint", 0.006934492134001572),
            ("arm_flex_joint", -0.9667444069999931),
            ("arm_roll_joint", -1.9071775823999815),
            ("wrist_flex_joint", -0.2564800853779372),
            ("wrist_roll_joint", -1.7774640168159725),
        ],
        position: [0.43782836377585843, 1.9649661747190603, 0.6344790234711795],
        quaternion_wxyz: [
            0.8439720692862303,
            -0.00216896530993092,
            0.436848325045589,
            -0.3112394299555668,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 0.5448583952000376),
            ("base_y_joint", -1.4288303731999576),
            ("base_yaw_joint", 0.597480858400047),
            ("head_pan_joint", -1.4151949156249515),
            ("head_tilt_joint", -0.1853210144640003),
            ("arm_lift_joint", 0.11668151042701054),
            ("arm_flex_joint", -0.6486371075999955),
            ("arm_roll_joint", -1.2709629835999294),
            ("wrist_flex_joint", 0.2429483746800143),
            ("wrist_roll_joint", -1.1539737099919216),
        ],
        position: [0.8354735380086638, -1.1070492083033834, 0.8497252174722061],
        quaternion_wxyz: [
            0.7314756666766057,
            -0.092722483992243,
            0.28842373812234995,
            0.6108663006827709,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 1.1810729940000328),
            ("base_y_joint", -0.7926157743999624),
            ("base_yaw_joint", 1.2336954572000423),
            ("head_pan_joint", -0.818743729249956),
            ("head_tilt_joint", 0.14710111340902676),
            ("arm_lift_joint", 0.2264285287199999),
            ("arm_flex_joint", -0.33052980819996947),
            ("arm_roll_joint", -0.6347483847999911),
            ("wrist_flex_joint", 0.7423768347380553),
            ("wrist_roll_joint", -0.5304834031679819),
        ],
        position: [1.13715758939327, -0.5402585999152989, 1.0196726049319407],
        quaternion_wxyz: [
            -0.06846806690233165,
            -0.2466026778577083,
            -0.048614687765076554,
            0.9654718303614919,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 1.817287592800028),
            ("base_y_joint", -0.15640117559996725),
            ("base_yaw_joint", 1.8699100559999806),
            ("head_pan_joint", -0.22229254287496047),
            ("head_tilt_joint", 0.47952324128199453),
            ("arm_lift_joint", 0.3361755470130089),
            ("arm_flex_joint", -0.012422508800000287),
            ("arm_roll_joint", 0.0014662140000609725),
            ("wrist_flex_joint", -1.898194705203993),
            ("wrist_roll_joint", 0.093006903656069),
        ],
        position: [1.6593599025391244, 0.08661868204472635, 0.9629907533297216],
        quaternion_wxyz: [
            -0.4802010912864949,
            0.5144310984707173,
            0.6340502758386927,
            0.32054298395433406,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -1.5464978083999767),
            ("base_y_joint", 0.4798134232000848),
            ("base_yaw_joint", -1.4938753451999673),
            ("head_pan_joint", 0.3741586435000883),
            ("head_tilt_joint", -1.278054630844978),
            ("arm_lift_joint", 0.4459225653059982),
            ("arm_flex_joint", -1.6943152093999743),
            ("arm_roll_joint", 0.6376808127999993),
            ("wrist_flex_joint", -1.3987662451459522),
            ("wrist_roll_joint", 0.7164972104800085),
        ],
        position: [-1.3420981911062135, 0.0096330761028408, 0.6296359932679654],
        quaternion_wxyz: [
            -0.27819349031791146,
            0.3849737557249879,
            -0.8689846175813175,
            0.1388139897661151,
        ],
    },
];

const PR2_TOOL: &[Case] = &[
    Case {
        q: &[
            ("base_x_joint", 0.0),
            ("base_y_joint", 0.0),
            ("base_yaw_joint", 0.0),
            ("torso_lift_joint", 0.0115),
            ("head_pan_joint", 0.0),
            ("head_tilt_joint", 0.6),
            ("r_shoulder_pan_joint", -0.0236),
            ("r_shoulder_lift_joint", 1.1073),
            ("r_upper_arm_roll_joint", -1.5567),
            ("r_elbow_flex_joint", -2.12),
            ("r_forearm_roll_joint", -1.4175),
            ("r_wrist_flex_joint", -1.8417),
            ("r_wrist_roll_joint", 0.2144),
        ],
        position: [
            0.009723381748533266,
            0.03193098189574528,
            0.5167336756731555,
        ],
        quaternion_wxyz: [
            -0.26733045081054274,
            -0.024957850739938874,
            -0.7694078504308332,
            0.5795887295757912,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -1.3637854011999906),
            ("base_y_joint", 0.6625258303999999),
            ("base_yaw_joint", -1.3111629379999954),
            ("torso_lift_joint", 0.21072400604290067),
            ("head_pan_joint", -1.258540474799986),
            ("head_tilt_joint", 0.7825867565334399),
            ("r_shoulder_pan_joint", -1.4908739685339845),
            ("r_shoulder_lift_joint", 0.8097416934195117),
            ("r_upper_arm_roll_joint", -1.4390583008149784),
            ("r_elbow_flex_joint", -0.6712302465199826),
            ("r_forearm_roll_joint", -1.1006730851999578),
            ("r_wrist_flex_joint", -0.6087103376795779),
            ("r_wrist_roll_joint", -1.0480506220000052),
        ],
        position: [-1.9875304729739158, 0.15334285496376113, 0.4339872210614213],
        quaternion_wxyz: [
            0.3823262498053094,
            -0.6831879120514239,
            0.6102010936444047,
            0.12139003604825582,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -0.7275708023999812),
            ("base_y_joint", 1.2987404292000235),
            ("base_yaw_joint", -0.6749483392000002),
            ("torso_lift_joint", 0.2574062522298503),
            ("head_pan_joint", -0.6223258759999908),
            ("head_tilt_joint", 1.0478023552621998),
            ("r_shoulder_pan_joint", -1.0829646863949574),
            ("r_shoulder_lift_joint", 1.0721643100595397),
            ("r_upper_arm_roll_joint", -1.0175661291099813),
            ("r_elbow_flex_joint", -0.3769809945750111),
            ("r_forearm_roll_joint", -0.46445848639996257),
            ("r_wrist_flex_joint", -0.30746272514780704),
            ("r_wrist_roll_joint", -0.41183602319995316),
        ],
        position: [-0.791443094578663, 0.5671544849739047, 0.3573357532417846],
        quaternion_wxyz: [
            0.763499003650961,
            -0.3904494752769766,
            0.4816956518514446,
            -0.18052085105974733,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -0.09135620359998597),
            ("base_y_joint", 1.9349550279999903),
            ("base_yaw_joint", -0.03873374040000499),
            ("torso_lift_joint", 0.30408849841679997),
            ("head_pan_joint", 0.013888722800004416),
            ("head_tilt_joint", -0.35444204600904017),
            ("r_shoulder_pan_joint", -0.6750554042559302),
            ("r_shoulder_lift_joint", -0.3153130733004324),
            ("r_upper_arm_roll_joint", -0.596073957404947),
            ("r_elbow_flex_joint", -1.932731742629987),
            ("r_forearm_roll_joint", 0.17175611240008948),
            ("r_wrist_flex_joint", -1.9002151126159823),
            ("r_wrist_roll_joint", 0.22437857560009888),
        ],
        position: [0.047529308510575075, 1.6856729523621459, 1.3034131778681013],
        quaternion_wxyz: [
            -0.28124742851577716,
            -0.19853869209061406,
            -0.7784861529289782,
            0.524825286542151,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 0.5448583952000376),
            ("base_y_joint", -1.4288303731999576),
            ("base_yaw_joint", 0.597480858400047),
            ("torso_lift_joint", 0.057270744603753795),
            ("head_pan_joint", 0.6501033215999996),
            ("head_tilt_joint", -0.08922644728025647),
            ("r_shoulder_pan_joint", -0.26714612211690314),
            ("r_shoulder_lift_joint", -0.05289045666038089),
            ("r_upper_arm_roll_joint", -0.17458178569998783),
            ("r_elbow_flex_joint", -1.638482490684963),
            ("r_forearm_roll_joint", 0.8079707112000278),
            ("r_wrist_flex_joint", -1.5989675000841577),
            ("r_wrist_roll_joint", 0.8605931744000372),
        ],
        position: [0.9523899377319941, -1.5738137305946096, 1.185677442944401],
        quaternion_wxyz: [
            -0.26930237583231587,
            0.4681093510824208,
            -0.7222957994961543,
            0.43201694854539685,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 1.1810729940000328),
            ("base_y_joint", -0.7926157743999624),
            ("base_yaw_joint", 1.2336954572000423),
            ("torso_lift_joint", 0.10395299079070344),
            ("head_pan_joint", 1.2863179204000517),
            ("head_tilt_joint", 0.17598915144847982),
            ("r_shoulder_pan_joint", 0.1407631600221606),
            ("r_shoulder_lift_joint", 0.2095321599796237),
            ("r_upper_arm_roll_joint", 0.24691038600504678),
            ("r_elbow_flex_joint", -1.3442332387399913),
            ("r_forearm_roll_joint", 1.4441853100000799),
            ("r_wrist_flex_joint", -1.297719887552387),
            ("r_wrist_roll_joint", 1.4968077732000893),
        ],
        position: [1.7132382540788231, -0.3472895677058374, 1.1036974907490902],
        quaternion_wxyz: [
            -0.488803896829074,
            0.8634380967726292,
            -0.09077811996629805,
            0.08546775077043173,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", 1.817287592800028),
            ("base_y_joint", -0.15640117559996725),
            ("base_yaw_joint", 1.8699100559999806),
            ("torso_lift_joint", 0.1506352369776531),
            ("head_pan_joint", 1.92253251919999),
            ("head_tilt_joint", 0.44120475017726346),
            ("r_shoulder_pan_joint", 0.5486724421611511),
            ("r_shoulder_lift_joint", 0.4719547766196752),
            ("r_upper_arm_roll_joint", -1.9815974422899942),
            ("r_elbow_flex_joint", -1.0499839867949674),
            ("r_forearm_roll_joint", -1.9196000911999818),
            ("r_wrist_flex_joint", -0.9964722750205622),
            ("r_wrist_roll_joint", -1.8669776279999724),
        ],
        position: [1.4235627889254185, 0.03307113844011883, 0.40831624298520297],
        quaternion_wxyz: [
            -0.2640804578328141,
            0.6380802533000315,
            -0.23635754702474324,
            -0.6835570291525247,
        ],
    },
    Case {
        q: &[
            ("base_x_joint", -1.5464978083999767),
            ("base_y_joint", 0.4798134232000848),
            ("base_yaw_joint", -1.4938753451999673),
            ("torso_lift_joint", 0.1973174831646069),
            ("head_pan_joint", -1.441252881999958),
            ("head_tilt_joint", 0.7064203489059997),
            ("r_shoulder_pan_joint", -1.6080201123027853),
            ("r_shoulder_lift_joint", 0.7343773932596799),
            ("r_upper_arm_roll_joint", -1.5601052705849596),
            ("r_elbow_flex_joint", -0.7557347348499959),
            ("r_forearm_roll_joint", -1.2833854923999297),
            ("r_wrist_flex_joint", -0.6952246624887914),
            ("r_wrist_roll_joint", -1.230763029200034),
        ],
        position: [
            -2.2805176334203656,
            0.15349861354948968,
            0.43162387069402464,
        ],
        quaternion_wxyz: [
            0.3087063376931837,
            -0.6783296830067225,
            0.6100344645896059,
            0.2691230020509843,
        ],
    },
];

fn check(robot: &str, tip: &str, cases: &[Case]) {
    let r = Robot::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("robots")
            .join(robot),
    )
    .unwrap();
    let chain = Chain::new(&r, tip).unwrap();
    let mut scratch = chain.scratch();
    let mut x = vec![0.0; chain.dof()];
    for (k, case) in cases.iter().enumerate() {
        let mut q = r.nominal();
        for (name, v) in case.q {
            q[r.joint_index(name)
                .unwrap_or_else(|| panic!("{robot}: no joint {name}"))] = *v;
        }
        let [w, i, j, kq] = case.quaternion_wxyz;
        let want = UnitQuaternion::from_quaternion(Quaternion::new(w, i, j, kq));
        // The tree and the compiled chain agree with the reference.
        let tree = r.link_pose(&q, tip).unwrap();
        chain.vars_of(&q, &mut x);
        let fast = chain.fk(&x, &mut scratch);
        for pose in [tree, fast] {
            let p = pose.translation.vector;
            for a in 0..3 {
                assert!(
                    (p[a] - case.position[a]).abs() < 1e-9,
                    "{robot} case {k}: {p:?}"
                );
            }
            assert!(pose.rotation.angle_to(&want) < 1e-9, "{robot} case {k}");
        }
    }
}

#[test]
fn hsr_palm_matches_the_reference_description() {
    check("hsr", "hand_palm_link", HSR_PALM);
}

#[test]
fn pr2_tool_frame_matches_the_reference_description() {
    check("pr2", "r_gripper_tool_frame", PR2_TOOL);
}
